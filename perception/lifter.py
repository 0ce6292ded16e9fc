"""VideoPose5CH: the causal dilated temporal convolution lifter (DESIGN §2), and the VideoPose3D baseline.

The network follows VideoPose3D's ``TemporalModel`` (Pavllo et al., CVPR 2019) with the
output layer widened to five channels per joint, as in Wang et al. (Sensors 2026):

* input: 2D joints in **normalised image coordinates** ((u − cx)/fx, (v − cy)/fy), shape
  (B, T, J_in, 2), so one model serves any resolution and field of view;
* output per frame: (J_out, 5) = root-relative 3D joints (x, y, z) in **metres** in the
  OpenCV camera axes, then the refined 2D joints (u, v) in normalised image coordinates.
  ``out_features = 3`` gives the VideoPose3D baseline (3D only).

Layers, for filter widths (k0, k1, …, kn) and C channels::

    expand:  conv1d(J_in·in_features → C, k0)            + BN + ReLU + Dropout
    block i: conv1d(C → C, k_i, dilation k0·…·k_{i−1})    + BN + ReLU + Dropout
             conv1d(C → C, 1)                             + BN + ReLU + Dropout
             + residual (the block's input, sliced to the valid length)
    shrink:  conv1d(C → J_out·out_features, 1)  (with bias; every other conv has none)
    refined 2D (``residual_2d``): output channels 3:5 + the output frame's own 2D input

With ``residual_2d`` (the default) the refined-2D channels are predicted as a correction
to the output frame's input 2D rather than from scratch: a parameter-free skip that this
project adds to the paper's architecture. Without it the refined 2D starts far from the
input and, under the paper's loss (whose smooth-L1 term is quadratic and tiny for errors
of a few pixels), a CPU-length training run left it 4× worse than the detector input it
was meant to refine (11.8 px against 2.9 px, `perception/weights` history). It needs
J_in = J_out and in_features = 2; parameter counts are unchanged.

All convolutions are valid (unpadded), so the receptive field is the product of the
filter widths: 243 frames for the default (3, 3, 3, 3, 3). In the **causal** model the
output for a window belongs to its *last* frame and the residuals keep the last frames
of their input; in the **centre-frame** model (``causal=False``, the VideoPose3D
default) it belongs to the middle frame and the residuals keep the middle frames. The
weights are the same in both; only this slicing differs.

Two formulations share one set of weights, as in VideoPose3D:

* :meth:`TemporalLifter.forward` — the full-sequence form with dilated convolutions:
  T ≥ receptive_field input frames give T − receptive_field + 1 outputs, one per window;
* :meth:`TemporalLifter.forward_strided` — the single-output training form (convolution
  stride = kernel width, no dilation), for batches of windows of exactly receptive_field
  frames; it computes only the activations that the one output needs.

Beside this module: :mod:`~diverfollow.perception.streaming` runs a trained model one
camera frame at a time (:class:`~diverfollow.perception.streaming.StreamingLifter`), with
per-layer ring buffers, so the cost of a frame does not depend on the receptive field;
:mod:`~diverfollow.perception.losses` holds the paper's training loss;
:mod:`~diverfollow.perception.lifter_weights` saves and safely loads trained weights.
Inputs are normalised with :func:`diverfollow.camera.normalise_pixels`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import ArrayLike, NDArray
from torch import nn

from diverfollow.skeleton import NUM_JOINTS

__all__ = ["TemporalLifter", "lift_sequence", "pad_edges"]

#: VideoPose3D's BatchNorm momentum.
BN_MOMENTUM = 0.1


class TemporalLifter(nn.Module):
    """VideoPose3D-style dilated temporal convolution lifter (VideoPose5CH by default).

    Args:
        num_joints_in: joints of the 2D input (16, the Human3.6M 16-joint order).
        in_features: coordinates per input joint (2: normalised image u, v).
        num_joints_out: joints of the output (16).
        out_features: channels per output joint: 5 for VideoPose5CH (x, y, z root-relative
            in metres, then refined u, v in normalised image coordinates), 3 for the
            VideoPose3D baseline (x, y, z only).
        filter_widths: odd kernel widths of the expand conv and of each residual block's
            dilated conv; the receptive field is their product (243 for 3, 3, 3, 3, 3).
        channels: width C of every hidden layer (1024 in the paper).
        dropout: dropout probability after every ReLU (0.25).
        causal: True — each output belongs to the last frame of its window (the
            paper's online model); False — to the centre frame (VideoPose3D's default,
            used by the baseline ablation).

    Attributes:
        receptive_field: frames of 2D input that one output sees.
        dilations: dilation of each residual block's conv in the full-sequence form
            (3, 9, 27, 81 for the default widths).
    """

    def __init__(
        self,
        num_joints_in: int = NUM_JOINTS,
        in_features: int = 2,
        num_joints_out: int = NUM_JOINTS,
        out_features: int = 5,
        filter_widths: Sequence[int] = (3, 3, 3, 3, 3),
        channels: int = 1024,
        dropout: float = 0.25,
        causal: bool = True,
        residual_2d: bool = True,
    ) -> None:
        super().__init__()
        for name, value in (
            ("num_joints_in", num_joints_in),
            ("in_features", in_features),
            ("num_joints_out", num_joints_out),
            ("out_features", out_features),
            ("channels", channels),
        ):
            if not (isinstance(value, (int, np.integer)) and value >= 1):
                raise ValueError(f"lifter.{name} must be a positive integer, got {value!r}")
        widths = tuple(filter_widths)
        if len(widths) < 1 or not all(isinstance(w, (int, np.integer)) and w >= 1 and w % 2 == 1 for w in widths):
            raise ValueError(f"lifter.filter_widths must be one or more odd positive integers, got {filter_widths!r}")
        if not (0.0 <= dropout < 1.0):
            raise ValueError(f"lifter.dropout must be in [0, 1), got {dropout!r}")

        self.num_joints_in = int(num_joints_in)
        self.in_features = int(in_features)
        self.num_joints_out = int(num_joints_out)
        self.out_features = int(out_features)
        self.filter_widths: tuple[int, ...] = tuple(int(w) for w in widths)
        self.channels = int(channels)
        self.causal = bool(causal)
        self.receptive_field: int = math.prod(self.filter_widths)
        self.dilations: tuple[int, ...] = tuple(math.prod(self.filter_widths[: i + 1]) for i in range(len(widths) - 1))
        self.residual_2d = bool(residual_2d) and self.out_features == 5
        if self.residual_2d and (self.num_joints_in != self.num_joints_out or self.in_features != 2):
            raise ValueError(
                "lifter.residual_2d needs num_joints_in == num_joints_out and in_features == 2, "
                f"got {self.num_joints_in} → {self.num_joints_out} joints, in_features {self.in_features}"
            )

        C = self.channels
        self.drop = nn.Dropout(dropout)
        self.expand_conv = nn.Conv1d(self.num_joints_in * self.in_features, C, self.filter_widths[0], bias=False)
        self.expand_bn = nn.BatchNorm1d(C, momentum=BN_MOMENTUM)
        self.layers_conv = nn.ModuleList()
        self.layers_bn = nn.ModuleList()
        for k in self.filter_widths[1:]:
            # Weights are stored once, dilation-free; the full-sequence form passes the
            # dilation to F.conv1d, the strided form a stride instead.
            self.layers_conv.append(nn.Conv1d(C, C, k, bias=False))
            self.layers_bn.append(nn.BatchNorm1d(C, momentum=BN_MOMENTUM))
            self.layers_conv.append(nn.Conv1d(C, C, 1, bias=False))
            self.layers_bn.append(nn.BatchNorm1d(C, momentum=BN_MOMENTUM))
        self.shrink = nn.Conv1d(C, self.num_joints_out * self.out_features, 1)
        if self.residual_2d:
            # The refined 2D starts as the input itself: zero the 2D rows of the output layer.
            rows = torch.arange(self.num_joints_out * self.out_features).reshape(self.num_joints_out, -1)[:, 3:5]
            with torch.no_grad():
                self.shrink.weight[rows.reshape(-1)] = 0.0
                assert self.shrink.bias is not None
                self.shrink.bias[rows.reshape(-1)] = 0.0

    @property
    def output_lag(self) -> int:
        """Frames between an output's own frame and the last input frame of its window.

        0 for the causal model; (receptive_field − 1) / 2 for the centre-frame model.
        """
        return 0 if self.causal else (self.receptive_field - 1) // 2

    def _check_input(self, x: torch.Tensor, min_frames: int, exact: bool) -> None:
        expected = f"(B, T, {self.num_joints_in}, {self.in_features})"
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"lifter input must be a torch.Tensor of shape {expected}, got {type(x).__name__}")
        if x.ndim != 4 or x.shape[2] != self.num_joints_in or x.shape[3] != self.in_features:
            raise ValueError(
                f"lifter input must have shape {expected} (batch, frames, joints, coords), got {tuple(x.shape)}"
            )
        if exact and x.shape[1] != min_frames:
            raise ValueError(
                f"forward_strided takes windows of exactly receptive_field = {min_frames} frames, "
                f"got T = {x.shape[1]}; "
                "use forward() for longer sequences"
            )
        if x.shape[1] < min_frames:
            raise ValueError(
                f"lifter input needs T >= receptive_field = {min_frames} frames, got T = {x.shape[1]}; "
                "pad the sequence with pad_edges() first"
            )

    def conv_bn(self, index: int) -> tuple[nn.Conv1d, nn.BatchNorm1d]:
        """The ``index``-th conv of the residual blocks (2·i: block i's dilated conv, 2·i + 1: its 1×1) and its BN."""
        return cast(nn.Conv1d, self.layers_conv[index]), cast(nn.BatchNorm1d, self.layers_bn[index])

    def _block(self, x: torch.Tensor, i: int, k: int, stride: int, dilation: int, residual_start: int) -> torch.Tensor:
        residual = (
            x[:, :, residual_start::stride]
            if stride > 1
            else x[:, :, residual_start : residual_start + x.shape[2] - (k - 1) * dilation]
        )
        conv, bn = self.conv_bn(2 * i)
        x = self.drop(F.relu(bn(F.conv1d(x, conv.weight, None, stride=stride, dilation=dilation))))
        conv, bn = self.conv_bn(2 * i + 1)
        x = self.drop(F.relu(bn(conv(x))))
        return residual + x

    def _shrink(self, x: torch.Tensor, own_2d: torch.Tensor) -> torch.Tensor:
        """The output layer; ``own_2d`` (B, T', J, 2) is each output frame's 2D input."""
        batch, _, frames = x.shape
        out = self.shrink(x)  # (B, J·F, T')
        out = out.permute(0, 2, 1).reshape(batch, frames, self.num_joints_out, self.out_features)
        if self.residual_2d:
            out = torch.cat([out[..., 0:3], out[..., 3:5] + own_2d], dim=-1)
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Full-sequence form: one output per window of receptive_field frames.

        Args:
            x: (B, T, J_in, in_features) 2D joints in normalised image coordinates,
                T ≥ receptive_field.

        Returns:
            (B, T − receptive_field + 1, J_out, out_features). Output n belongs to input
            frame n + receptive_field − 1 − output_lag (the window's last frame when causal).
        """
        self._check_input(x, self.receptive_field, exact=False)
        h = x.reshape(x.shape[0], x.shape[1], -1).permute(0, 2, 1)
        h = self.drop(F.relu(self.expand_bn(self.expand_conv(h))))
        for i, (k, d) in enumerate(zip(self.filter_widths[1:], self.dilations, strict=True)):
            pad = (k - 1) * d // 2
            # Causal: the residual keeps the last frames (start 2·pad); centre: the middle.
            start = 2 * pad if self.causal else pad
            h = self._block(h, i, k, stride=1, dilation=d, residual_start=start)
        first = self.receptive_field - 1 - self.output_lag
        return self._shrink(h, x[:, first : first + h.shape[2]])

    def forward_strided(self, x: torch.Tensor) -> torch.Tensor:
        """Single-output training form: windows of exactly receptive_field frames.

        Same weights and same result as :meth:`forward` on the same window, but each conv
        uses stride = kernel width and no dilation, so only the activations that the one
        output needs are computed (VideoPose3D's ``TemporalModelOptimized1f``).

        Args:
            x: (B, receptive_field, J_in, in_features), normalised image coordinates.

        Returns:
            (B, 1, J_out, out_features).
        """
        self._check_input(x, self.receptive_field, exact=True)
        h = x.reshape(x.shape[0], x.shape[1], -1).permute(0, 2, 1)
        k0 = self.filter_widths[0]
        h = self.drop(F.relu(self.expand_bn(F.conv1d(h, self.expand_conv.weight, None, stride=k0))))
        for i, k in enumerate(self.filter_widths[1:]):
            # Of each group of k frames the residual keeps the last (causal) or the middle.
            start = k - 1 if self.causal else k // 2
            h = self._block(h, i, k, stride=k, dilation=1, residual_start=start)
        own = self.receptive_field - 1 - self.output_lag
        return self._shrink(h, x[:, own : own + 1])


def pad_edges(keypoints: torch.Tensor, receptive_field: int, causal: bool = True) -> torch.Tensor:
    """Edge-pad a sequence so that the full-sequence form gives one output per input frame.

    As VideoPose3D pads its test sequences: the causal model gets receptive_field − 1
    copies of the first frame in front; the centre-frame model (receptive_field − 1) / 2
    copies of the first frame in front and as many of the last frame behind.

    Args:
        keypoints: (B, T, J, C) sequence.
        receptive_field: the model's receptive field in frames.
        causal: the model's ``causal`` flag.

    Returns:
        (B, T + receptive_field − 1, J, C).
    """
    if keypoints.ndim != 4 or keypoints.shape[1] < 1:
        raise ValueError(f"pad_edges takes a (B, T, J, C) sequence with T >= 1, got {tuple(keypoints.shape)}")
    total = receptive_field - 1
    front = total if causal else total // 2
    back = total - front
    first = keypoints[:, :1].expand(-1, front, -1, -1)
    last = keypoints[:, -1:].expand(-1, back, -1, -1)
    return torch.cat([first, keypoints, last], dim=1)


@torch.no_grad()
def lift_sequence(model: TemporalLifter, keypoints_2d: ArrayLike) -> NDArray[np.float32]:
    """Lift a whole (T, J_in, in_features) sequence offline, one output per frame.

    The sequence is edge-padded (:func:`pad_edges`) and run through :meth:`TemporalLifter.forward`
    in eval mode; output t belongs to frame t. Input in normalised image coordinates.

    Returns:
        (T, J_out, out_features): 3D root-relative joints in metres, then refined 2D.
    """
    seq = torch.as_tensor(np.asarray(keypoints_2d), dtype=torch.float32)
    if seq.ndim != 3:
        raise ValueError(f"lift_sequence takes a (T, J, C) sequence, got shape {tuple(seq.shape)}")
    was_training = model.training
    model.eval()
    try:
        out = model(pad_edges(seq[None], model.receptive_field, model.causal))[0]
    finally:
        model.train(was_training)
    return out.numpy()
