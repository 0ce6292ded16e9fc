"""The 16-joint diver skeleton (Human3.6M 16-joint order, Martinez et al.) and its body frame."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import ArrayLike

from diverfollow.geometry import FloatArray

JOINT_NAMES: tuple[str, ...] = (
    "Hip",
    "RHip",
    "RKnee",
    "RAnkle",
    "LHip",
    "LKnee",
    "LAnkle",
    "Spine",
    "Thorax",
    "Head",
    "LShoulder",
    "LElbow",
    "LWrist",
    "RShoulder",
    "RElbow",
    "RWrist",
)
NUM_JOINTS = len(JOINT_NAMES)
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINT_NAMES)}

HIP, RHIP, RKNEE, RANKLE, LHIP, LKNEE, LANKLE, SPINE, THORAX, HEAD = range(10)
LSHOULDER, LELBOW, LWRIST, RSHOULDER, RELBOW, RWRIST = range(10, 16)

#: Parent of each joint in the kinematic tree (−1 for the root).
PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 8, 10, 11, 8, 13, 14)

#: The 8 limbs whose known lengths drive the scale correction (DESIGN §3).
LIMBS: tuple[tuple[int, int], ...] = (
    (LSHOULDER, LELBOW),
    (LELBOW, LWRIST),
    (RSHOULDER, RELBOW),
    (RELBOW, RWRIST),
    (LHIP, LKNEE),
    (LKNEE, LANKLE),
    (RHIP, RKNEE),
    (RKNEE, RANKLE),
)

#: Index permutation that swaps left and right joints (for flip augmentation).
FLIP_PERMUTATION: tuple[int, ...] = tuple(
    JOINT_INDEX[name[0].translate(str.maketrans("LR", "RL")) + name[1:]] if name[0] in "LR" and name[1].isupper() else i
    for i, name in enumerate(JOINT_NAMES)
)


class BodyFrame(NamedTuple):
    """The diver's torso frame expressed in some parent frame (DESIGN §4).

    ``rotation`` has the body axes as columns (R_parent_body); ``origin`` is the Spine joint.
    """

    rotation: FloatArray
    origin: FloatArray


def body_frame(joints: ArrayLike) -> BodyFrame:
    """Torso frame of a (16, 3) joint array, in the joints' own frame.

    Origin at Spine; x = unit(Thorax − Hip); pseudo-y = unit(RShoulder − LShoulder);
    z = unit(x × pseudo-y); y = z × x (paper eqs 6–13).
    """
    J = np.ascontiguousarray(joints, dtype=np.float64)
    if J.shape != (NUM_JOINTS, 3):
        raise ValueError(f"joints must have shape ({NUM_JOINTS}, 3), got {J.shape}")
    rotation = np.empty((3, 3))
    status = _body_axes(J, rotation)
    if status == 1:
        raise ValueError("degenerate skeleton: Thorax−Hip or RShoulder−LShoulder has zero length")
    if status == 2:
        raise ValueError("degenerate skeleton: the spine is parallel to the shoulder line")
    return BodyFrame(rotation=rotation, origin=J[SPINE].copy())


@njit(cache=True)
def _body_axes(J: np.ndarray, out: np.ndarray) -> int:
    """Write the body axes as columns of ``out``; 0 on success, 1 or 2 for a degenerate skeleton.

    Compiled: it runs every env step, where numpy's cross products on 3-vectors cost tens
    of microseconds.
    """
    x0, x1, x2 = J[THORAX, 0] - J[HIP, 0], J[THORAX, 1] - J[HIP, 1], J[THORAX, 2] - J[HIP, 2]
    s0 = J[RSHOULDER, 0] - J[LSHOULDER, 0]
    s1 = J[RSHOULDER, 1] - J[LSHOULDER, 1]
    s2 = J[RSHOULDER, 2] - J[LSHOULDER, 2]
    nx, ns = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2), math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    if nx < 1e-9 or ns < 1e-9:
        return 1
    x0, x1, x2 = x0 / nx, x1 / nx, x2 / nx
    z0, z1, z2 = x1 * s2 - x2 * s1, x2 * s0 - x0 * s2, x0 * s1 - x1 * s0
    nz = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
    if nz < 1e-9 * ns:
        return 2
    z0, z1, z2 = z0 / nz, z1 / nz, z2 / nz
    out[0, 0], out[1, 0], out[2, 0] = x0, x1, x2
    out[0, 1], out[1, 1], out[2, 1] = z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0
    out[0, 2], out[1, 2], out[2, 2] = z0, z1, z2
    return 0


def limb_lengths(joints: ArrayLike) -> FloatArray:
    """Lengths (m) of the 8 :data:`LIMBS` of a (…, 16, 3) joint array."""
    J = np.asarray(joints, dtype=np.float64)
    a = np.array([i for i, _ in LIMBS])
    b = np.array([j for _, j in LIMBS])
    return np.linalg.norm(J[..., a, :] - J[..., b, :], axis=-1)


#: The skeleton's bones: bone j joins joint j + 1 to its parent PARENTS[j + 1].
NUM_BONES = NUM_JOINTS - 1


def bone_lengths(joints: ArrayLike) -> FloatArray:
    """Lengths (m) of the 15 bones (joint ``j + 1`` to its parent, for j = 0…14) of a (…, 16, 3) joint array."""
    J = np.asarray(joints, dtype=np.float64)
    return np.linalg.norm(J[..., 1:, :] - J[..., list(PARENTS[1:]), :], axis=-1)
