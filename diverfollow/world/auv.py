"""The BlueROV2 Heavy in MuJoCo: :class:`Hydrodynamics` steps it under a pilot's command.

The vehicle is built from one module per job: :mod:`~diverfollow.world.auv_params` (the
cited parameters), :mod:`~diverfollow.world.auv_model` (the MJCF body),
:mod:`~diverfollow.world.thrusters` (geometry, allocation, saturation) and
:mod:`~diverfollow.world.hydrodynamics` (Fossen's equations and how they enter MuJoCo).
This module holds the roll/pitch autopilot and the physics loop that runs them together
(:class:`Hydrodynamics`); import each name from its own module.

Frames: world z up (MuJoCo's); body frame at the centre of gravity, x forward, y left,
z up. SI units throughout.

Roll/pitch autopilot. With these parameters the Munk moment (Z_ẇ − X_u̇)·u·w outgrows
the hydrostatic righting stiffness B·BG ≈ 1.3 N·m/rad above u ≈ 0.33 m/s (and its roll
counterpart above ≈ 0.34 m/s of sway), so the open-loop vehicle pitches (rolls) over at
cruise speed. The real Heavy is flown with ArduSub holding roll and pitch level
("stabilize"); :meth:`Hydrodynamics.step` does the same at every physics substep: a PD
law on the tilt, τ_roll,pitch = −k_p·e − k_d·(p, q) (:func:`_attitude_hold_torque`), with
e ≈ (roll, pitch) from the quaternion and p, q the body rates from ``qvel``, is added to the
pilot's wrench ``command · max_wrench`` on (surge, sway, heave, yaw), and the 6-D wrench
is allocated to the eight thrusters (:func:`~diverfollow.world.thrusters.allocate_into`, the law of
:meth:`ThrusterAllocation.allocate`): minimum-norm thrusts (the pseudo-inverse gives roll
and pitch to the four vertical thrusters only), the hold served first, the pilot's part
scaled down as a whole into the headroom the hold leaves. A PD hold leaves a steady tilt
of (disturbing moment)/(k_p + B·BG): under half a degree at full surge or full sway
alone, about 4–5° when full surge (or sway) and full heave are combined (the Munk moment
of u·w, or v·w, at θ = 0). ``Hydrodynamics.apply`` remains the open-loop path: it applies
a given thrust wrench once, with no hold.

The physics loop. :meth:`Hydrodynamics.step` runs its substeps compiled (numba), calling
MuJoCo's C ``mj_step`` through ctypes with the addresses of the ``MjModel``/``MjData``
(the bindings' private ``_address``): through the Python bindings each substep would pay
about 2 µs of call overhead on top of a ~3–5 µs ``mj_step``. Should the C library not be
found, or ``_address`` be gone from a newer ``mujoco``, the same kernels run from a
Python loop instead (bit for bit the same result, measured about twice as slow: 3.6 µs
against 1.8 µs per substep of the world's dynamics twin), with one warning saying so.
"""

from __future__ import annotations

import ctypes
import functools
import math
import pathlib
import warnings
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
from numba import njit
from numba.core.errors import NumbaError

from diverfollow.geometry import FloatArray
from diverfollow.world.auv_params import AUVParams
from diverfollow.world.hydrodynamics import fossen_coefficients, fossen_xfrc
from diverfollow.world.thrusters import ThrusterAllocation, allocate_into, wrench_into


@njit(cache=True)
def _attitude_hold_torque(qpos: np.ndarray, qvel: np.ndarray, gains: np.ndarray) -> tuple[float, float]:
    """Roll and pitch torques (N·m, about body x and y) of the PD attitude hold.

    ``qpos`` (7,) and ``qvel`` (6,) are the free joint's slices; ``gains`` (4,) is
    (kp_roll, kp_pitch, kd_roll, kd_pitch). The error is the tilt: the rotation that
    takes the body's up axis to world up, as a rotation vector in body axes, e =
    α n̂ with α the angle between them and n̂ = (u_y, −u_x)/|(u_x, u_y)| for
    u = Rᵀ e_z, world up seen from the body. e equals (roll, pitch) exactly for a pure
    roll or a pure pitch and to first order otherwise, does not depend on yaw, has no
    gimbal singularity, and grows monotonically up to a full capsize. The torque is
    τ = −kp·e − kd·(p, q) with p, q the body rates.
    """
    n = 1.0 / math.sqrt(qpos[3] ** 2 + qpos[4] ** 2 + qpos[5] ** 2 + qpos[6] ** 2)
    w, x, y, z = qpos[3] * n, qpos[4] * n, qpos[5] * n, qpos[6] * n
    up_x = 2.0 * (x * z - w * y)
    up_y = 2.0 * (y * z + w * x)
    up_z = 1.0 - 2.0 * (x * x + y * y)
    horizontal = math.sqrt(up_x * up_x + up_y * up_y)
    per_unit = math.atan2(horizontal, up_z) / horizontal if horizontal > 1e-12 else 1.0
    roll_error, pitch_error = per_unit * up_y, -per_unit * up_x
    return (
        -gains[0] * roll_error - gains[2] * qvel[3],
        -gains[1] * pitch_error - gains[3] * qvel[4],
    )


def _load_c_mj_step() -> Callable[[int, int], None]:
    """``mj_step`` of the MuJoCo C library that the ``mujoco`` package ships and has loaded.

    Called from compiled code, it lets :meth:`Hydrodynamics.step` run its substeps
    without returning to Python between them: through the Python bindings, each substep
    pays about 2 µs of call overhead on top of a ~3–5 µs ``mj_step``.
    """
    folder = pathlib.Path(mujoco.__file__).parent
    version = mujoco.__version__
    for name in (f"libmujoco.so.{version}", f"libmujoco.{version}.dylib", "mujoco.dll"):
        if (folder / name).exists():
            function = ctypes.CDLL(str(folder / name)).mj_step
            function.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
            function.restype = None
            return function
    raise ImportError(f"MuJoCo {version}'s C library was not found next to the mujoco package in {folder}")


def _substep_loop(mj_step: Callable[[Any, Any], None]) -> Callable[..., None]:
    """The substep loop of :meth:`Hydrodynamics.step` around a given ``mj_step(model, data)``.

    Compiled with ``mj_step`` the C function (called with the structs' addresses), or run
    as Python with ``mujoco.mj_step`` (called with the ``MjModel``/``MjData``): one loop,
    the same kernels, the same result bit for bit.
    """

    def substeps(
        model: Any,
        data: Any,
        n_substeps: int,
        qpos: np.ndarray,
        qvel: np.ndarray,
        xfrc: np.ndarray,
        command: np.ndarray,
        current_world: np.ndarray,
        current_accel_world: np.ndarray,
        coefficients: np.ndarray,
        hold: bool,
        gains: np.ndarray,
        unit_thrusts: np.ndarray,
        matrix: np.ndarray,
        max_wrench: np.ndarray,
        forward_limit: float,
        reverse_limit: float,
        work: np.ndarray,
    ) -> None:
        """``n_substeps`` times: hold torques, allocation, thrust wrench, :func:`fossen_xfrc`, ``mj_step``.

        The hold's torques (:func:`_attitude_hold_torque`, zero unless ``hold``) and the
        pilot's ``command`` go to :func:`allocate_into`. ``work`` (3, 8) is scratch space;
        its row 0 holds the last substep's thrusts (N), the first six entries of row 2 their
        body wrench.
        """
        thrusts, pilot, tau = work[0], work[1], work[2, :6]
        for _ in range(n_substeps):
            roll_torque, pitch_torque = 0.0, 0.0
            if hold:
                roll_torque, pitch_torque = _attitude_hold_torque(qpos, qvel, gains)
            allocate_into(
                thrusts, pilot, unit_thrusts, max_wrench, command, roll_torque, pitch_torque, forward_limit,
                reverse_limit,
            )  # fmt: skip
            wrench_into(matrix, thrusts, tau)
            fossen_xfrc(qpos, qvel, xfrc, tau, current_world, current_accel_world, coefficients)
            mj_step(model, data)

    return substeps


_python_substeps = _substep_loop(mujoco.mj_step)


@functools.cache
def _compiled_substeps() -> Callable[..., None] | None:
    """The compiled substep loop, or None (after one warning) where it cannot be built.

    Built on first use: it loads MuJoCo's C library (:func:`_load_c_mj_step`), compiles
    the loop around its ``mj_step`` and runs it for zero substeps on an empty model, which
    exercises the ``_address`` of ``MjModel`` and ``MjData``. Not cached on disk: numba
    cannot cache a function that calls through a ctypes pointer.
    """
    try:
        kernel = njit(_substep_loop(_load_c_mj_step()))
        probe_model = mujoco.MjModel.from_xml_string("<mujoco/>")
        probe_data = mujoco.MjData(probe_model)
        work = np.zeros((3, 8))
        kernel(
            probe_model._address, probe_data._address, 0, np.zeros(7), np.zeros(6), np.zeros(6), np.zeros(4),
            np.zeros(3), np.zeros(3), np.zeros((5, 6)), True, np.zeros(4), np.zeros((8, 6)), np.zeros((6, 8)),
            np.zeros(4), 1.0, 1.0, work,
        )  # fmt: skip
    except (OSError, ImportError, AttributeError, NumbaError) as error:
        warnings.warn(
            f"diverfollow.world.auv: the compiled physics loop is unavailable ({type(error).__name__}: {error}); "
            "Hydrodynamics.step runs the same kernels from a Python loop instead, about twice as slow",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    return kernel


class Hydrodynamics:
    """Thrusters, the roll/pitch autopilot, Fossen hydrodynamics and buoyancy on the MuJoCo AUV body.

    The body must carry only the rigid-body mass and inertia of ``params`` at its origin
    (as :func:`~diverfollow.world.auv_model.auv_body_xml` builds it); added mass, damping, Coriolis terms of the
    added mass, the current and buoyancy are applied here, weight by MuJoCo, all through
    the AUV's row of ``data.xfrc_applied``. See the module docstring for the derivation.

    :meth:`step` is the closed-loop path the world uses: it takes the pilot's normalised
    command and, at every physics substep, runs the attitude hold (if
    ``params.attitude_hold``), allocates to the thrusters (:attr:`allocation`), applies
    thrust and hydrodynamics and calls ``mj_step``. :meth:`apply` is the open-loop
    path: it applies a given body wrench once and must be called before every
    ``mj_step``. An integrator that evaluates forces once per step (Euler,
    implicitfast) reproduces Fossen's acceleration exactly; RK4 would hold the applied
    wrench over its stages.

    A failed thruster (``failed_thruster``, the scenario's ``faults.failed_thruster``)
    produces no thrust in :meth:`step`: its column of the thrust-to-wrench map is zero,
    while the allocation, which does not know, still commands it.

    Attributes:
        params: the vehicle's parameters.
        allocation: the :class:`ThrusterAllocation` of ``params`` that :meth:`step` uses.
        body_id: the AUV body's id in the model.
        failed_thruster: index (0–7) of the thruster that produces nothing in :meth:`step`, or −1.
    """

    def __init__(
        self, params: AUVParams, model: mujoco.MjModel, body_name: str = "auv", failed_thruster: int = -1
    ) -> None:
        body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body_name)
        if body_id < 0:
            raise ValueError(f"the MuJoCo model has no body named {body_name!r}; build it with auv_body_xml()")
        joint = int(model.body_jntadr[body_id])
        if model.body_jntnum[body_id] != 1 or model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"body {body_name!r} must have exactly one joint, a free joint")
        if not math.isclose(float(model.body_mass[body_id]), params.mass, rel_tol=1e-9):
            raise ValueError(
                f"body {body_name!r} has mass {model.body_mass[body_id]:g} kg, expected params.mass = {params.mass:g}"
            )
        if not np.allclose(model.body_inertia[body_id], params.inertia, rtol=1e-9, atol=0.0):
            raise ValueError(
                f"body {body_name!r} has inertia {model.body_inertia[body_id].tolist()} kg·m², "
                f"expected params.inertia = {list(params.inertia)} (rigid body only; added mass is applied here)"
            )
        if not (np.allclose(model.body_ipos[body_id], 0.0) and np.allclose(model.body_iquat[body_id], (1, 0, 0, 0))):
            raise ValueError(f"body {body_name!r} must have its centre of mass and principal axes at its origin")
        if not np.allclose(model.opt.gravity, (0.0, 0.0, -params.gravity)):
            raise ValueError(
                f"model gravity must be (0, 0, {-params.gravity:g}) m/s² to match params.gravity, "
                f"got {model.opt.gravity.tolist()}"
            )
        if model.opt.density != 0.0 or model.opt.viscosity != 0.0:
            raise ValueError(
                "MuJoCo's own fluid model must be off (option density=0 viscosity=0), "
                f"got density={model.opt.density:g}, viscosity={model.opt.viscosity:g}"
            )
        self.params = params
        self.allocation = ThrusterAllocation(params)
        n_thrusters = self.allocation.matrix.shape[1]
        if isinstance(failed_thruster, bool) or failed_thruster not in range(-1, n_thrusters):
            raise ValueError(
                f"failed_thruster must be -1 (none) or a thruster index 0-{n_thrusters - 1}, got {failed_thruster!r}"
            )
        self.failed_thruster = int(failed_thruster)
        # What the thrusts really produce: the allocation's map, less a failed thruster's column.
        self._thrust_matrix = self.allocation.matrix
        if self.failed_thruster >= 0:
            self._thrust_matrix = self.allocation.matrix.copy()
            self._thrust_matrix[:, self.failed_thruster] = 0.0
        self.body_id = int(body_id)
        self._model = model
        self._qpos_adr = int(model.jnt_qposadr[joint])
        self._dof_adr = int(model.jnt_dofadr[joint])
        self._coefficients = fossen_coefficients(params)
        self._no_current_accel = np.zeros(3)
        self._hold = params.attitude_hold
        self._gains = np.array([*params.attitude_kp, *params.attitude_kd])
        # Scratch of the compiled loop: row 0 the last thrusts, row 1 the pilot's, row 2 the wrench.
        self._work = np.zeros((3, 8))
        # Views into the last MjData seen (see _bind); an MjData never moves its buffers,
        # so they stay valid while it lives, and apply() need not fetch them every call.
        self._data: mujoco.MjData | None = None
        self._views: tuple[np.ndarray, np.ndarray, np.ndarray] = (np.zeros(7), np.zeros(6), np.zeros(6))

    def __getstate__(self) -> dict[str, object]:
        # The views would unpickle as copies detached from the unpickled MjData: rebind instead.
        state = self.__dict__.copy()
        state["_data"] = None
        state["_views"] = (np.zeros(7), np.zeros(6), np.zeros(6))
        return state

    @property
    def last_thrusts(self) -> FloatArray:
        """The thrusts (8,) in N of the last substep of the last :meth:`step` (zeros before the first).

        Order of ``thruster_0`` … ``thruster_7``; positive is forward thrust; a failed
        thruster's is 0 (what it produced, not what the allocation asked of it). A copy.
        """
        thrusts = self._work[0].copy()
        if self.failed_thruster >= 0:
            thrusts[self.failed_thruster] = 0.0
        return thrusts

    def _bind(self, data: mujoco.MjData) -> None:
        """Take views of ``data``'s free-joint state and of the AUV's ``xfrc_applied`` row."""
        if data.qpos.shape != (self._model.nq,) or data.xfrc_applied.shape != (self._model.nbody, 6):
            raise ValueError("data does not belong to the model this Hydrodynamics was built for")
        q, d = self._qpos_adr, self._dof_adr
        self._views = (data.qpos[q : q + 7], data.qvel[d : d + 6], data.xfrc_applied[self.body_id])
        self._data = data

    @staticmethod
    def _command(command: FloatArray) -> np.ndarray:
        c = np.asarray(command, dtype=np.float64)
        if c.shape != (4,):
            raise ValueError(f"command must have shape (4,) (surge, sway, heave, yaw), got shape {c.shape}")
        return c

    def attitude_torque(self, data: mujoco.MjData) -> FloatArray:
        """The attitude hold's (roll, pitch) torque (2,) in N·m for the state in ``data``; zeros with the hold off.

        τ = −kp·e − kd·(p, q), with e the tilt error (≈ roll, pitch; see the README) and
        p, q the body rates; before thruster saturation.
        """
        if not self._hold:
            return np.zeros(2)
        if data is not self._data:
            self._bind(data)
        qpos, qvel, _ = self._views
        return np.array(_attitude_hold_torque(qpos, qvel, self._gains))

    def thrusts(self, data: mujoco.MjData, command: FloatArray) -> FloatArray:
        """The thrusts (8,) in N that :meth:`step` would command for ``command`` (4,) at the state in ``data``.

        ``self.allocation.allocate(command, self.attitude_torque(data))``: attitude hold
        first, pilot command scaled into the headroom left (see
        :meth:`ThrusterAllocation.allocate`). A failed thruster is commanded all the same.
        """
        return self.allocation.allocate(self._command(command), self.attitude_torque(data))

    def apply(
        self,
        data: mujoco.MjData,
        tau_body: FloatArray,
        current_world: FloatArray,
        current_accel_world: FloatArray | None = None,
    ) -> None:
        """Set the AUV's ``data.xfrc_applied`` row for the state in ``data`` and a given thrust wrench (open loop).

        Args:
            data: the simulation state; its AUV ``xfrc_applied`` row is overwritten.
            tau_body: (6,) float64 thrust wrench in the body frame: force (N), torque about the CG (N·m),
                e.g. ``allocation.wrench(thrusts)``.
            current_world: (3,) float64 water velocity in the world frame (m/s).
            current_accel_world: (3,) float64 its time derivative (m/s²); None for a steady current.
        """
        if data is not self._data:
            self._bind(data)
        qpos, qvel, xfrc = self._views
        accel = self._no_current_accel if current_accel_world is None else current_accel_world
        fossen_xfrc(qpos, qvel, xfrc, tau_body, current_world, accel, self._coefficients)

    def step(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        command: FloatArray,
        current_world: FloatArray,
        n_substeps: int,
        current_accel_world: FloatArray | None = None,
    ) -> None:
        """Advance ``n_substeps`` physics steps under the pilot's normalised ``command``.

        Each substep: the attitude hold's torques from the present state (if
        ``params.attitude_hold``), the allocation of those and of ``command`` to the
        thrusters (:meth:`thrusts`), the thrust wrench and hydrodynamics (:meth:`apply`),
        then ``mj_step``. ``command`` (4,) is (surge, sway, heave, yaw) in [−1, 1] (clipped),
        a fraction of ``allocation.max_wrench`` on each axis; it, ``current_world`` (3,)
        (m/s, world frame) and ``current_accel_world`` (3,) (m/s²; None: steady) are held
        over the substeps. :attr:`last_thrusts` holds the last substep's thrusts after.
        The loop runs compiled and calls MuJoCo's C ``mj_step`` directly (where that cannot
        be built, the same loop runs in Python, with a warning: see the module docstring);
        either way the result is bit for bit that of the Python loop ``t = thrusts(data,
        command); apply(data, allocation.wrench(t), ...); mujoco.mj_step(model, data)``
        (with a failed thruster, ``t`` has 0 in its place before the wrench).

        Raises:
            ValueError: ``command`` is not four finite numbers, or ``model`` is not this one's.
        """
        if model is not self._model:
            raise ValueError("step() must be given the model this Hydrodynamics was built for")
        c = self._command(command)
        if data is not self._data:
            self._bind(data)
        qpos, qvel, xfrc = self._views
        accel = self._no_current_accel if current_accel_world is None else current_accel_world
        a = self.allocation
        compiled = _compiled_substeps()
        if compiled is None:
            loop, model_handle, data_handle = _python_substeps, model, data
        else:
            loop, model_handle, data_handle = compiled, model._address, data._address
        loop(
            model_handle,
            data_handle,
            int(n_substeps),
            qpos,
            qvel,
            xfrc,
            c,
            current_world,
            accel,
            self._coefficients,
            self._hold,
            self._gains,
            a.unit_thrusts,
            self._thrust_matrix,
            a.max_wrench,
            a.forward_limit_n,
            a.reverse_limit_n,
            self._work,
        )
