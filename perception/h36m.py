"""Human3.6M in VideoPose3D's file format, as lifter training data.

VideoPose3D (Pavllo et al., CVPR 2019) distributes Human3.6M as ``data_3d_h36m.npz``
(world-frame mocap joints, m) and ``data_2d_h36m_*.npz`` (a detector's 2D joints per camera,
px). :func:`load_h36m_3d` and :func:`load_h36m_2d` read them and map the joints to our 16
(:data:`diverfollow.skeleton.JOINT_NAMES`); :class:`H36MCamera` holds a calibrated camera
(OpenCV axes; fx ≠ fy); :func:`h36m_camera_sequences` turns them into
:class:`~diverfollow.perception.sequences.CameraSequence`, the same unit as the generated
data. Nothing of the dataset is shipped: the user brings the files and the calibration.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np
from numpy.typing import ArrayLike

from diverfollow.camera import project_to_pixels
from diverfollow.geometry import FloatArray, quat_to_mat
from diverfollow.io import load_npz_object
from diverfollow.perception.sequences import CameraSequence

__all__ = [
    "H36M_17_JOINT_NAMES",
    "H36M_17_TO_16",
    "H36M_32_TO_17",
    "H36MCamera",
    "h36m_camera_sequences",
    "load_h36m_2d",
    "load_h36m_3d",
]

#: VideoPose3D's 17-joint Human3.6M layout ("h36m"), in its order.
H36M_17_JOINT_NAMES: tuple[str, ...] = (
    "Hip", "RHip", "RKnee", "RFoot", "LHip", "LKnee", "LFoot", "Spine", "Thorax", "Neck/Nose", "Head",
    "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
)  # fmt: skip
#: Indices of the 17 kept joints among Human3.6M's 32 mocap joints, as VideoPose3D keeps
#: them (its ``Human36mDataset`` removes joints 4, 5, 9, 10, 11, 16, 20–24 and 28–31: the
#: toe/site markers, the duplicated thorax/neck markers and the hand/thumb sites).
H36M_32_TO_17: tuple[int, ...] = (0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27)
#: Indices into the 17 of our 16 joints: all but "Neck/Nose" (17-index 9), as Martinez et
#: al.'s 16-joint skeleton does. RFoot/LFoot are the ankle joint centres (our RAnkle/LAnkle).
H36M_17_TO_16: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 10, 11, 12, 13, 14, 15, 16)


def _load_npz_dict(path: str | Path, key: str) -> Mapping[str, Mapping[str, object]]:
    """The dict ``subject → action → data`` under ``key`` of a VideoPose3D ``.npz`` (read safely)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path_npz: no such file {str(path)!r}")
    try:
        data = load_npz_object(path, key)
    except ValueError as exc:
        raise ValueError(f"path_npz: {exc}; is it a VideoPose3D file?") from None
    if not isinstance(data, Mapping):
        # ValueError, not TypeError: a bad file, not a bad argument type.
        raise ValueError(f"path_npz: {key!r} in {str(path)!r} must hold a dict subject → action → data")
    return data


def load_h36m_3d(path_npz: str | Path) -> dict[str, dict[str, FloatArray]]:
    """Load VideoPose3D's ``data_3d_h36m.npz``: subject → action → (T, 16, 3) world joints (m).

    The file's ``positions_3d`` holds (T, 32, 3) Human3.6M mocap joints in the world frame
    (metres, as VideoPose3D's ``prepare_data_h36m.py`` writes them). The 17 joints of
    :data:`H36M_32_TO_17` are kept, then the 16 of :data:`H36M_17_TO_16`. Already-17-joint
    arrays are accepted too. Use :meth:`H36MCamera.world_to_camera` for camera frames.
    """
    data = _load_npz_dict(path_npz, "positions_3d")
    out: dict[str, dict[str, FloatArray]] = {}
    for subject, actions in data.items():
        out[subject] = {}
        for action, positions in actions.items():
            p = np.asarray(positions, dtype=np.float64)
            if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] not in (32, 17):
                raise ValueError(f"path_npz: positions_3d[{subject!r}][{action!r}] must be (T, 32, 3), got {p.shape}")
            if p.shape[1] == 32:
                p = p[:, list(H36M_32_TO_17)]
            out[subject][action] = p[:, list(H36M_17_TO_16)]
    return out


def load_h36m_2d(path_npz: str | Path) -> tuple[dict[str, dict[str, list[FloatArray]]], dict[str, object]]:
    """Load VideoPose3D's ``data_2d_h36m_*.npz``: (subject → action → 4 × (T, 16, 2) px, metadata).

    ``positions_2d[subject][action]`` is a list with one (T, 17, 2) pixel array per camera
    (VideoPose3D's order of the 4 Human3.6M cameras); ``metadata`` describes the layout
    (``num_joints`` 17, ``keypoints_symmetry``). Only the 17-joint "h36m" layout is
    accepted; the joints are mapped to our 16 with :data:`H36M_17_TO_16`.
    """
    data = _load_npz_dict(path_npz, "positions_2d")
    metadata: dict[str, object] = load_npz_object(path_npz, "metadata", missing_ok=True) or {}
    if metadata.get("num_joints", 17) != 17:
        raise ValueError(
            f"path_npz: metadata num_joints must be 17 (the 'h36m' layout), got {metadata.get('num_joints')!r}"
        )
    out: dict[str, dict[str, list[FloatArray]]] = {}
    for subject, actions in data.items():
        out[subject] = {}
        for action, views in actions.items():
            arrays = []
            for cam, kp in enumerate(cast(Sequence[ArrayLike], views)):
                k = np.asarray(kp, dtype=np.float64)
                if k.ndim != 3 or k.shape[1] != 17 or k.shape[2] < 2:
                    raise ValueError(
                        f"path_npz: positions_2d[{subject!r}][{action!r}][{cam}] must be (T, 17, 2), got {k.shape}"
                    )
                arrays.append(k[:, list(H36M_17_TO_16), :2])
            out[subject][action] = arrays
    return out, metadata


@dataclass(frozen=True)
class H36MCamera:
    """A calibrated Human3.6M camera (pinhole part; the dataset's small lens distortion is ignored).

    The parameters are not shipped: take them from the dataset's calibration (as
    VideoPose3D tabulates them in ``common/h36m_dataset.py``: per camera ``center`` and
    ``focal_length`` in px, ``res_w``/``res_h``, and per subject ``orientation`` — a
    (w, x, y, z) quaternion, R_world_cam — and ``translation``, the camera centre in the
    world in mm; use :meth:`from_videopose3d`). The camera axes are OpenCV's.

    rotation_world_cam: (3, 3) R_world_cam.
    position_world_m: (3,) camera centre (m, world).
    fx, fy, cx, cy: px. width, height: px.
    """

    rotation_world_cam: FloatArray
    position_world_m: FloatArray
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_videopose3d(
        cls,
        orientation_wxyz: ArrayLike,
        translation_mm: ArrayLike,
        center_px: ArrayLike,
        focal_length_px: ArrayLike,
        res_w: int,
        res_h: int,
    ) -> H36MCamera:
        """From VideoPose3D's calibration fields (translation in mm, as in its tables)."""
        cx, cy = (float(c) for c in np.asarray(center_px).reshape(2))
        fx, fy = (float(f) for f in np.asarray(focal_length_px).reshape(2))
        return cls(
            quat_to_mat(orientation_wxyz),
            np.asarray(translation_mm, dtype=np.float64).reshape(3) / 1000.0,
            fx,
            fy,
            cx,
            cy,
            int(res_w),
            int(res_h),
        )

    def world_to_camera(self, joints_world: ArrayLike) -> FloatArray:
        """World points (…, 3) (m) → OpenCV camera frame (m): R_world_camᵀ (p − c)."""
        return (np.asarray(joints_world, dtype=np.float64) - self.position_world_m) @ self.rotation_world_cam


def h36m_camera_sequences(
    positions_3d: Mapping[str, Mapping[str, FloatArray]],
    positions_2d: Mapping[str, Mapping[str, Sequence[FloatArray]]] | None,
    cameras: Mapping[str, Sequence[H36MCamera]],
    rate_hz: float,
) -> list[CameraSequence]:
    """Human3.6M as :class:`CameraSequence`: one per (subject, action, camera).

    Args:
        positions_3d: from :func:`load_h36m_3d` (world frame, m).
        positions_2d: from :func:`load_h36m_2d` (the detector's 2D, e.g. CPN), or None to
            use the exact projections of the 3D.
        cameras: subject → its 4 :class:`H36MCamera` in the 2D file's camera order.
        rate_hz: the frame rate of the arrays (Human3.6M is 50 Hz; subsample the arrays to
            the camera rate first, since the lifter's training rate must equal its camera rate).
    """
    out: list[CameraSequence] = []
    for subject, actions in positions_3d.items():
        if subject not in cameras:
            raise ValueError(f"cameras: no cameras for subject {subject!r}")
        for action, joints_world in actions.items():
            for view, cam in enumerate(cameras[subject]):
                joints_cam = cam.world_to_camera(joints_world)
                if positions_2d is None:
                    kp = project_to_pixels(joints_cam, cam)
                else:
                    kp = np.asarray(positions_2d[subject][action][view], dtype=np.float64)
                    n = min(kp.shape[0], joints_cam.shape[0])  # VideoPose3D trims the longer one too
                    kp, joints_cam = kp[:n], joints_cam[:n]
                out.append(CameraSequence(joints_cam, kp, cam, rate_hz, f"{subject}/{action}", view, subject))
    return out

