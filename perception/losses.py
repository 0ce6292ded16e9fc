"""Training losses of the lifter, in torch (differentiable): the paper's loss and a bone-length term.

* :func:`mpjpe` — mean per-joint position error (m) of root-relative 3D joints;
* :func:`lifter_loss` — VideoPose5CH's L = λ·MPJPE(3D) + (1 − λ)·SmoothL1_β(2D) (Wang et al. 2026);
* :func:`bone_length_loss` — mean absolute bone-length error (m), an optional term this project adds;
* :func:`image_size_loss` — the error of the pose's size across the image once its bones have the
  true lengths: the depth error it brings to the pose solver, another optional term of this project;
* :func:`bone_direction_loss` — the mean angle error of the bones, as 1 − cos: a third optional term.

The numpy metrics reported by the evaluation live in :mod:`diverfollow.perception.metrics`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from diverfollow.skeleton import PARENTS

__all__ = [
    "PAPER_BETA", "PAPER_LAMBDA", "bone_direction_loss", "bone_length_loss", "image_size", "image_size_loss",
    "lifter_loss", "mpjpe", "with_true_bone_lengths",
]

#: Paper's loss weights (Wang et al. 2026): L = λ·MPJPE + (1 − λ)·SmoothL1_β.
PAPER_LAMBDA = 0.46
PAPER_BETA = 0.2


def mpjpe(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean per-joint position error: mean over all joints and frames of ‖p̂ − p‖ (metres).

    Args:
        predicted, target: (…, J, 3) root-relative 3D joints.
    """
    if predicted.shape != target.shape or predicted.shape[-1] != 3:
        raise ValueError(
            "mpjpe takes two (..., J, 3) tensors of equal shape, "
            f"got {tuple(predicted.shape)} and {tuple(target.shape)}"
        )
    return torch.linalg.vector_norm(predicted - target, dim=-1).mean()


def lifter_loss(
    pred: torch.Tensor,
    target_3d: torch.Tensor,
    target_2d: torch.Tensor,
    lam: float = PAPER_LAMBDA,
    beta: float = PAPER_BETA,
) -> torch.Tensor:
    """VideoPose5CH training loss L = λ·MPJPE(3D) + (1 − λ)·SmoothL1_β(2D) (Wang et al. 2026).

    SmoothL1_β(e) = 0.5·e²/β for |e| < β, else |e| − 0.5·β, averaged over every 2D
    coordinate (``torch.nn.functional.smooth_l1_loss``). The 3D term is in metres, the 2D
    term in normalised image coordinates, as the network's outputs are.

    Args:
        pred: (B, 16, 5) network output for the current frame (x, y, z, u, v).
        target_3d: (B, 16, 3) root-relative camera-frame joints (m).
        target_2d: (B, 16, 2) camera-frame joints projected with the camera model,
            normalised image coordinates.
        lam: λ ∈ [0, 1], the weight of the 3D term (paper: 0.46).
        beta: β > 0 of the smooth-L1 term (paper: 0.2).

    Returns:
        Scalar loss tensor.
    """
    if pred.ndim != 3 or pred.shape[-1] != 5:
        raise ValueError(f"lifter_loss takes pred of shape (B, J, 5) (x, y, z, u, v), got {tuple(pred.shape)}")
    if target_3d.shape != pred.shape[:-1] + (3,) or target_2d.shape != pred.shape[:-1] + (2,):
        raise ValueError(
            f"lifter_loss targets must be (B, J, 3) and (B, J, 2) matching pred {tuple(pred.shape)}, "
            f"got {tuple(target_3d.shape)} and {tuple(target_2d.shape)}"
        )
    if not (0.0 <= lam <= 1.0):
        raise ValueError(f"lifter_loss lam must be in [0, 1], got {lam!r}")
    if not beta > 0.0:
        raise ValueError(f"lifter_loss beta must be > 0, got {beta!r}")
    loss_3d = mpjpe(pred[..., :3], target_3d)
    loss_2d = F.smooth_l1_loss(pred[..., 3:5], target_2d, beta=beta)
    return lam * loss_3d + (1.0 - lam) * loss_2d


#: (child, parent) of the 15 bones of the 16-joint skeleton.
_BONES = torch.tensor([(j, p) for j, p in enumerate(PARENTS) if p >= 0], dtype=torch.long)


def _bone_vectors(name: str, pred_3d: torch.Tensor, target_3d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The 15 bones' vectors (child − parent, (..., 15, 3)) of both poses, checked as ``name`` takes them."""
    if pred_3d.shape != target_3d.shape or pred_3d.shape[-2:] != (len(PARENTS), 3):
        raise ValueError(
            f"{name} takes two (..., {len(PARENTS)}, 3) tensors of one shape, "
            f"got {tuple(pred_3d.shape)} and {tuple(target_3d.shape)}"
        )
    child, parent = _BONES[:, 0], _BONES[:, 1]
    return pred_3d[..., child, :] - pred_3d[..., parent, :], target_3d[..., child, :] - target_3d[..., parent, :]


def bone_length_loss(pred_3d: torch.Tensor, target_3d: torch.Tensor) -> torch.Tensor:
    """Mean absolute error (m) of the lengths of the skeleton's 15 bones.

    MPJPE alone lets a lifter that is unsure of a limb's direction in depth pull the
    joint towards the mean and so shorten the limb; the limb-length scale correction
    (eqs 4–5) then scales the whole pose up by the shortfall and the pose solver puts the
    diver too far away. This term penalises the shortening directly (a bone-length
    consistency loss in the sense of Chen et al., "Anatomy-aware 3D human pose
    estimation", 2021); it is not the paper's and is off unless asked for.

    Args:
        pred_3d, target_3d: (..., 16, 3) joints (m), any root.
    """
    pred_bone, true_bone = _bone_vectors("bone_length_loss", pred_3d, target_3d)
    pred_len = torch.linalg.vector_norm(pred_bone, dim=-1)
    true_len = torch.linalg.vector_norm(true_bone, dim=-1)
    return (pred_len - true_len).abs().mean()


def bone_direction_loss(pred_3d: torch.Tensor, target_3d: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Mean 1 − cos of the angle between each of the 15 lifted bones and the true one.

    What the pose solver keeps of the lifted shape is its bone directions (the limb-length
    scale correction and the shape refinement give the bones their lengths); MPJPE weighs a
    bone by how far its error carries down the chain, so a wrist's error counts the shoulder's
    and the elbow's too, and a forearm pointed into the image instead of out of it costs
    less than the shoulder's small tilt that moves the whole arm. This term weighs every bone
    alike and is largest for a bone whose sign along the line of sight is wrong, the error
    that moves a limb's depth (not the paper's; off unless asked for).

    Args:
        pred_3d, target_3d: (..., 16, 3) joints (m), any root.
        eps: a bone shorter than this (m) counts with this length.
    """
    pred_bone, true_bone = _bone_vectors("bone_direction_loss", pred_3d, target_3d)
    cos = F.cosine_similarity(pred_bone, true_bone, dim=-1, eps=eps)
    return (1.0 - cos).mean()


def image_size(joints_3d: torch.Tensor) -> torch.Tensor:
    """The pose's size across the image plane: RMS distance (m) of its joints' (x, y) from their mean.

    Args:
        joints_3d: (..., 16, 3) joints (m, camera axes: z along the optical axis).

    Returns:
        (...) sizes.
    """
    xy = joints_3d[..., :2] - joints_3d[..., :2].mean(dim=-2, keepdim=True)
    return xy.square().sum(dim=-1).mean(dim=-1).sqrt()


def with_true_bone_lengths(pred_3d: torch.Tensor, target_3d: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """``pred_3d`` rebuilt from its root along its own bone directions with ``target_3d``'s bone lengths.

    The torch twin of :func:`~diverfollow.perception.pose_solver.with_bone_lengths`
    (differentiable; a bone shorter than ``eps`` m keeps its direction's value at ``eps``).
    """
    joints = [pred_3d[..., 0, :]]
    for child, parent in enumerate(PARENTS):
        if parent < 0:
            continue
        bone = pred_3d[..., child, :] - pred_3d[..., parent, :]
        norm = torch.linalg.vector_norm(bone, dim=-1, keepdim=True).clamp_min(eps)
        length = torch.linalg.vector_norm(target_3d[..., child, :] - target_3d[..., parent, :], dim=-1, keepdim=True)
        joints.append(joints[parent] + bone * (length / norm))
    return torch.stack(joints, dim=-2)


def image_size_loss(pred_3d: torch.Tensor, target_3d: torch.Tensor) -> torch.Tensor:
    """Mean |log(size(p̂′) / size(p))|: the depth error the lifted shape brings to the pose solver.

    p̂′ is the lifted pose with the true bone lengths along its bone directions (what the
    limb-length scale correction and the shape refinement make of it), and size is
    :func:`image_size`, its extent across the image. A fit of a shape of that extent to
    the diver's image that kept its orientation would put him at size(p̂′) / size(p) times
    his distance (weak perspective; PnP, free to turn the shape, takes up part of it), so
    this is the log depth-ratio error the shape brings, whatever the error in the pose's
    rotation about the optical axis. MPJPE weighs it with every other joint error: a
    lifter unsure how far a bone points into the image draws it flatter, and a flattened
    shape with the true bone lengths is too wide, which places the diver too far.

    Args:
        pred_3d, target_3d: (..., 16, 3) root-relative joints (m, camera axes).
    """
    if pred_3d.shape != target_3d.shape or pred_3d.shape[-2:] != (len(PARENTS), 3):
        raise ValueError(
            f"image_size_loss takes two (..., {len(PARENTS)}, 3) tensors of one shape, "
            f"got {tuple(pred_3d.shape)} and {tuple(target_3d.shape)}"
        )
    sized = with_true_bone_lengths(pred_3d, target_3d)
    return (image_size(sized).log() - image_size(target_3d).log()).abs().mean()
