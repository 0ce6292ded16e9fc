"""The 2D diver keypoint detector network: a small HRNet-style top-down heatmap net.

Top-down: the network sees a square RGB crop around one diver (cut from the frame by
:class:`~diverfollow.perception.heatmap_decoding.CropTransform`) and returns one heatmap per
joint of the Human3.6M 16-joint order (DESIGN, Skeleton). Its design follows HRNet (Sun et
al., "Deep High-Resolution Representation Learning for Human Pose Estimation", CVPR 2019):
a high-resolution branch is kept from the stem to the head, lower-resolution branches are
added beside it, and the branches exchange information repeatedly (multi-resolution
fusion), instead of HRNet-W48's four stages and four branches sized for a GPU, it has two
or three branches sized for a 2-core CPU::

    stem:        conv3×3(3 → 32, stride 2) + BN + ReLU, conv3×3(32 → w0, stride 2) + BN + ReLU
                 (stride 4: a 128×128 crop becomes 32×32), then ``stem_blocks`` basic blocks
    transition:  branch i ≥ 1 = conv3×3(w_{i-1} → w_i, stride 2) + BN + ReLU of branch i−1
                 (branch i runs at stride 4·2^i)
    module ×M:   every branch: ``blocks_per_module`` basic blocks (two conv3×3 + BN, residual)
                 fusion: branch j ← ReLU(Σ_i f_ij(branch i)), f_jj = identity,
                 i > j: conv1×1 + BN then nearest upsampling ×2^(i−j),
                 i < j: (j − i) conv3×3 stride 2 + BN (ReLU between them)
    head:        conv1×1(w0 → 16) on the stride-4 branch: the heatmaps

Input: (N, 3, S, S) float32, RGB, normalised per channel by :func:`normalise_crops`
(ImageNet mean and standard deviation of [0, 1] intensities), S = ``input_size`` (128 by
default). Output: (N, 16, S/4, S/4) heatmaps (32×32 at 128), stride :data:`HEATMAP_STRIDE`;
trained against the unbiased Gaussian targets of
:func:`~diverfollow.perception.heatmap_decoding.gaussian_heatmaps` (peak 1 at the joint),
so the peak value of a joint's heatmap is its confidence. Heatmap pixel k covers crop pixels
[4k, 4k + 4): its centre is crop pixel 4k + 1.5 (``heatmap_decoding.heatmap_to_crop``).

The default (widths 32, 64; one stem block; three modules of one block per branch: three
fusions) has 387,504 parameters (``HeatmapNet().num_parameters``). Measured on the 2-core
development machine (torch 2.13 CPU, 2 threads, 128×128): 4.6 ms per crop at batch 1 in
PyTorch, 1.3 ms in onnxruntime 1.31 (:func:`~diverfollow.perception.keypoint_detector.export_onnx`);
a training step (Adam, MSE) at batch 32 runs ~140 crops/s. Three branches (32, 64, 128)
cost 2.0 M parameters, 8 ms and ~90 crops/s.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import nn

from diverfollow.skeleton import NUM_JOINTS

__all__ = [
    "HEATMAP_STRIDE",
    "INPUT_MEAN",
    "INPUT_STD",
    "HeatmapNet",
    "normalise_crops",
]

#: Crop pixels per heatmap pixel along each axis.
HEATMAP_STRIDE = 4
#: Per-channel (R, G, B) mean and standard deviation of [0, 1] intensities subtracted and
#: divided by :func:`normalise_crops` (the ImageNet figures, as HRNet's input).
INPUT_MEAN = (0.485, 0.456, 0.406)
INPUT_STD = (0.229, 0.224, 0.225)
BN_MOMENTUM = 0.1


def normalise_crops(
    crops: NDArray[np.uint8], mean: Sequence[float] = INPUT_MEAN, std: Sequence[float] = INPUT_STD
) -> NDArray[np.float32]:
    """The network's input from RGB crops: (N, S, S, 3) uint8 → (N, 3, S, S) float32, normalised.

    Each channel c becomes (crop / 255 − mean[c]) / std[c].

    Raises:
        ValueError: ``crops`` is not (N, S, S, 3) uint8.
    """
    crops = np.asarray(crops)
    if crops.dtype != np.uint8 or crops.ndim != 4 or crops.shape[3] != 3 or crops.shape[1] != crops.shape[2]:
        raise ValueError(f"crops must be (N, S, S, 3) uint8 RGB, got {crops.shape} {crops.dtype}")
    scale = np.asarray(std, dtype=np.float32) * 255.0
    offset = np.asarray(mean, dtype=np.float32) * 255.0
    out = (crops.astype(np.float32) - offset) / scale
    return np.ascontiguousarray(out.transpose(0, 3, 1, 2))


def _conv_bn(c_in: int, c_out: int, kernel: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out, momentum=BN_MOMENTUM),
    )


class BasicBlock(nn.Module):
    """ResNet's basic block: conv3×3 + BN + ReLU, conv3×3 + BN, plus the input, ReLU."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = _conv_bn(channels, channels, 3)
        self.conv2 = _conv_bn(channels, channels, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.conv2(F.relu(self.conv1(x))))


class FusionModule(nn.Module):
    """One HRNet exchange unit: basic blocks on every branch, then each branch gets the sum of all."""

    def __init__(self, widths: Sequence[int], blocks: int) -> None:
        super().__init__()
        self.branches = nn.ModuleList(nn.Sequential(*(BasicBlock(w) for _ in range(blocks))) for w in widths)
        self.fuse = nn.ModuleList()
        for j, w_out in enumerate(widths):
            row = nn.ModuleList()
            for i, w_in in enumerate(widths):
                if i == j:
                    row.append(nn.Identity())
                elif i > j:  # lower resolution in: 1×1 to the target width, upsampled in forward
                    row.append(_conv_bn(w_in, w_out, 1))
                else:  # higher resolution in: one stride-2 conv per halving
                    steps: list[nn.Module] = []
                    for step in range(j - i):
                        last = step == j - i - 1
                        steps.append(_conv_bn(w_in, w_out if last else w_in, 3, stride=2))
                        if not last:
                            steps.append(nn.ReLU())
                    row.append(nn.Sequential(*steps))
            self.fuse.append(row)

    def forward(self, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        xs = [branch(x) for branch, x in zip(self.branches, xs, strict=True)]
        out = []
        for j, row in enumerate(self.fuse):
            total = xs[j]
            for i, f in enumerate(cast(nn.ModuleList, row)):
                if i == j:
                    continue
                y = f(xs[i])
                if i > j:
                    y = F.interpolate(y, scale_factor=float(2 ** (i - j)), mode="nearest")
                total = total + y
            out.append(F.relu(total))
        return out


class HeatmapNet(nn.Module):
    """HRNet-style top-down keypoint heatmap network for 2-core CPUs (module docstring).

    Args:
        input_size: side S of the square input crop (px); a multiple of 4·2^(branches − 1).
        widths: channels of each branch, highest resolution first (its length is the
            number of branches, 2 or more; HRNet-W32 uses 32, 64, 128, 256).
        stem_blocks: basic blocks at stride 4 before the first transition.
        num_modules: multi-resolution fusion modules (repeated exchanges).
        blocks_per_module: basic blocks on every branch inside each module.
        num_joints: heatmaps out (16, the Human3.6M order).

    Attributes:
        stride: crop pixels per heatmap pixel (:data:`HEATMAP_STRIDE`).
        heatmap_size: side of the output heatmaps, ``input_size // stride``.
    """

    def __init__(
        self,
        input_size: int = 128,
        widths: Sequence[int] = (32, 64),
        stem_blocks: int = 1,
        num_modules: int = 3,
        blocks_per_module: int = 1,
        num_joints: int = NUM_JOINTS,
    ) -> None:
        super().__init__()
        widths = tuple(widths)
        if len(widths) < 2 or not all(isinstance(w, (int, np.integer)) and w >= 1 for w in widths):
            raise ValueError(f"detector.widths must be two or more positive integers (one per branch), got {widths!r}")
        for name, value, low in (
            ("stem_blocks", stem_blocks, 0),
            ("num_modules", num_modules, 1),
            ("blocks_per_module", blocks_per_module, 1),
            ("num_joints", num_joints, 1),
        ):
            if not (isinstance(value, (int, np.integer)) and value >= low):
                raise ValueError(f"detector.{name} must be an integer >= {low}, got {value!r}")
        multiple = HEATMAP_STRIDE * 2 ** (len(widths) - 1)
        if not (isinstance(input_size, (int, np.integer)) and input_size >= multiple and input_size % multiple == 0):
            raise ValueError(
                f"detector.input_size must be a positive multiple of {multiple} (stride {HEATMAP_STRIDE} times "
                f"2^(branches - 1) for {len(widths)} branches), got {input_size!r}"
            )
        self.input_size = int(input_size)
        self.widths: tuple[int, ...] = tuple(int(w) for w in widths)
        self.stem_blocks = int(stem_blocks)
        self.num_modules = int(num_modules)
        self.blocks_per_module = int(blocks_per_module)
        self.num_joints = int(num_joints)
        self.stride = HEATMAP_STRIDE
        self.heatmap_size = self.input_size // HEATMAP_STRIDE

        w0 = self.widths[0]
        self.stem = nn.Sequential(
            _conv_bn(3, 32, 3, stride=2), nn.ReLU(), _conv_bn(32, w0, 3, stride=2), nn.ReLU(),
            *(BasicBlock(w0) for _ in range(self.stem_blocks)),
        )  # fmt: skip
        self.transitions = nn.ModuleList(
            nn.Sequential(_conv_bn(self.widths[i - 1], self.widths[i], 3, stride=2), nn.ReLU())
            for i in range(1, len(self.widths))
        )
        self.modules_ = nn.ModuleList(FusionModule(self.widths, self.blocks_per_module) for _ in range(num_modules))
        self.head = nn.Conv2d(w0, self.num_joints, 1)

    @property
    def num_parameters(self) -> int:
        """Trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def grow_from(self, smaller: HeatmapNet) -> None:
        """Start from ``smaller``, a trained net with this one's first branches: the same function, more room.

        ``smaller`` must equal this net in everything but its number of branches (its widths a
        prefix of these). Every tensor of ``smaller`` is copied into the same place here; the new
        branches keep their initialisation, and the batch norms of the exchanges that carry a new
        branch into an old one start at zero (scale and shift), so that the grown net computes
        exactly ``smaller``'s heatmaps until training moves them (HRNet grows its branches stage by
        stage; here a trained net is grown).

        Raises:
            ValueError: ``smaller`` is not such a net.
        """
        old = len(smaller.widths)
        same = (smaller.input_size, smaller.stem_blocks, smaller.num_modules, smaller.blocks_per_module,
                smaller.num_joints) == (self.input_size, self.stem_blocks, self.num_modules, self.blocks_per_module,
                                        self.num_joints)  # fmt: skip
        if not (same and old < len(self.widths) and tuple(smaller.widths) == self.widths[:old]):
            raise ValueError(
                f"detector: can grow only from a net with fewer branches and otherwise the same architecture "
                f"(widths a prefix of {list(self.widths)}), got widths {list(smaller.widths)}, input "
                f"{smaller.input_size}, {smaller.stem_blocks} stem blocks, {smaller.num_modules} modules of "
                f"{smaller.blocks_per_module} blocks"
            )
        ours = self.state_dict()
        for name, tensor in smaller.state_dict().items():
            if name not in ours or ours[name].shape != tensor.shape:
                raise ValueError(f"detector: {name} of the smaller net has no place in the grown one")
            ours[name] = tensor.detach().clone()
        self.load_state_dict(ours)
        with torch.no_grad():
            for module in self.modules_:
                module_ = cast(FusionModule, module)
                for j in range(old):
                    for i in range(old, len(self.widths)):
                        batch_norm = cast(nn.Sequential, cast(nn.ModuleList, module_.fuse[j])[i])[1]
                        assert isinstance(batch_norm, nn.BatchNorm2d)
                        batch_norm.weight.zero_()
                        batch_norm.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Heatmaps of a batch of normalised crops.

        Args:
            x: (N, 3, S, S) float crops from :func:`normalise_crops`, S = ``input_size``.

        Returns:
            (N, num_joints, S/4, S/4) heatmaps; heatmap pixel k is centred on crop pixel 4k + 1.5.
        """
        expected = f"(N, 3, {self.input_size}, {self.input_size})"
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            raise TypeError(f"detector input must be a float torch.Tensor of shape {expected}, got {type(x).__name__}")
        if x.ndim != 4 or tuple(x.shape[1:]) != (3, self.input_size, self.input_size):
            raise ValueError(f"detector input must have shape {expected} (normalised RGB crops), got {tuple(x.shape)}")
        branches = [self.stem(x)]
        for transition in self.transitions:
            branches.append(transition(branches[-1]))
        for module in self.modules_:
            branches = module(branches)
        return self.head(branches[0])
