"""VideoPose5CH: the causal dilated temporal convolution lifter (DESIGN §2), and its streaming form.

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

:class:`StreamingLifter` runs a trained model one camera frame at a time with per-layer
ring buffers, so the cost of a frame does not depend on the receptive field.
"""

from __future__ import annotations

import math
import statistics
import time
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple, cast

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import ArrayLike, NDArray
from torch import nn

from diverfollow.camera import PinholeCamera, normalise_pixels, pixels_from_normalised
from diverfollow.skeleton import NUM_JOINTS, PARENTS

__all__ = [
    "StreamingLifter",
    "StreamingOutput",
    "StreamingTiming",
    "TemporalLifter",
    "bone_length_loss",
    "denormalise_keypoints",
    "lift_sequence",
    "lifter_loss",
    "mpjpe",
    "normalise_keypoints",
    "pad_edges",
    "time_streaming_step",
]

#: Paper's loss weights (Wang et al. 2026): L = λ·MPJPE + (1 − λ)·SmoothL1_β.
PAPER_LAMBDA = 0.46
PAPER_BETA = 0.2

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
                f"forward_strided takes windows of exactly receptive_field = {min_frames} frames, got T = {x.shape[1]}; "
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
        for i, (k, d) in enumerate(zip(self.filter_widths[1:], self.dilations)):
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


class StreamingOutput(NamedTuple):
    """Result of one :meth:`StreamingLifter.push`.

    Attributes:
        pose: (J_out, out_features) float32 — root-relative 3D joints (m), then refined 2D
            (normalised image coordinates) — for frame ``frame − output_lag``. NaN until
            the track has had a valid input.
        input_held: True when this frame had no detection and the last valid 2D input was
            repeated in its place.
        frames_held: consecutive frames held so far (0 when this frame had a detection), so
            that a tracker can drop a track that has been held too long.
        frame: index of the pushed frame since ``reset()`` (0-based).
    """

    pose: NDArray[np.float32]
    input_held: bool
    frames_held: int
    frame: int


class _RingLayer:
    """One conv (+ folded BN) of the streaming lifter, with its input history."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, kernel: int, dilation: int) -> None:
        c_out, c_in, _ = weight.shape
        # (C_out, C_in, k) → (C_out, k·C_in), matching the oldest-first gathered history.
        self.weight = weight.permute(0, 2, 1).reshape(c_out, kernel * c_in).contiguous()
        self.bias = bias.contiguous()
        self.kernel = kernel
        self.dilation = dilation
        self.length = (kernel - 1) * dilation + 1
        # Doubled buffer: each input is written twice, so the last `length` inputs are
        # always one contiguous slice and the step needs no modular gather.
        self.history = torch.zeros(2 * self.length, c_in, dtype=weight.dtype)
        self.pos = 0
        self.taps = torch.arange(0, self.length, dilation)

    def fill(self, x: torch.Tensor) -> None:
        self.history[:] = x
        self.pos = 0

    def push(self, x: torch.Tensor) -> None:
        self.history[self.pos] = x
        self.history[self.pos + self.length] = x
        self.pos = (self.pos + 1) % self.length

    def window(self) -> torch.Tensor:
        """(length, C_in): the inputs at labels t − length + 1 … t, oldest first."""
        return self.history[self.pos : self.pos + self.length]

    def apply(self) -> torch.Tensor:
        taps = self.window()[:: self.dilation]
        return torch.addmv(self.bias, self.weight, taps.reshape(-1))


def _fold_bn(weight: torch.Tensor, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Fold eval-mode BN into the preceding bias-free conv: (C_out, C_in, k) weight and (C_out,) bias."""
    if bn.running_mean is None or bn.running_var is None or bn.weight is None or bn.bias is None:
        raise ValueError("StreamingLifter needs BatchNorm layers with running statistics and affine terms")
    scale = (bn.weight / torch.sqrt(bn.running_var + bn.eps)).detach().float().cpu()
    shift = bn.bias.detach().float().cpu() - bn.running_mean.detach().float().cpu() * scale
    return weight * scale[:, None, None], shift


class StreamingLifter:
    """Frame-by-frame inference of a :class:`TemporalLifter` with cached activations.

    Each conv of width k > 1 (the expand conv and each block's dilated conv) keeps a ring
    buffer of its own input history, (k − 1)·dilation + 1 vectors long; the 1×1 convs need
    none. A new frame runs every layer once on the newest taps of its buffer (a
    matrix–vector product with the BatchNorm folded into the weights), so the cost of a
    frame is one column of each layer, independent of the receptive field. The result is
    that of :meth:`TemporalLifter.forward` in eval mode over the same history, up to
    float32 rounding (≈ 3e-6 measured at the paper size).

    Defined behaviour:

    * **Track start** — the first valid frame is replicated to fill the receptive field
      (edge padding, as VideoPose3D pads sequences): output t equals the full-window
      forward over ``receptive_field − 1`` copies of frame 0 followed by frames 0…t.
      Since every activation of a constant input is constant in time, the buffers are
      filled with those constants in one pass.
    * **Missing detections** — ``push(None)`` repeats the last valid 2D input and marks
      the result ``input_held``. Before the first valid input of a track it returns a NaN
      pose and leaves the buffers empty.
    * **Centre-frame models** (``causal=False``) stream too, with the output lagging the
      input by ``output_lag`` = (receptive_field − 1) / 2 frames; no end padding is ever
      applied, since the stream has no end.

    The weights are copied (and BN folded) at construction: build a new StreamingLifter
    after changing the model. Runs under ``torch.no_grad`` in float32 on the CPU.

    Args:
        model: the trained lifter; its BatchNorm running statistics are used.
    """

    def __init__(self, model: TemporalLifter) -> None:
        self.num_joints_in = model.num_joints_in
        self.in_features = model.in_features
        self.num_joints_out = model.num_joints_out
        self.out_features = model.out_features
        self.receptive_field = model.receptive_field
        self.causal = model.causal
        self.output_lag = model.output_lag
        self.residual_2d = model.residual_2d
        self._inputs: deque[torch.Tensor] = deque(maxlen=self.output_lag + 1)
        with torch.no_grad():
            w, b = _fold_bn(model.expand_conv.weight.detach().float().cpu(), model.expand_bn)
            self._expand = _RingLayer(w, b, model.filter_widths[0], 1)
            # 1×1 convs need no history: they are plain (C_out, C_in) matrices.
            self._blocks: list[tuple[_RingLayer, torch.Tensor, torch.Tensor, int]] = []
            for i, (k, d) in enumerate(zip(model.filter_widths[1:], model.dilations)):
                conv, bn = model.conv_bn(2 * i)
                conv_w, b_w = _fold_bn(conv.weight.detach().float().cpu(), bn)
                conv, bn = model.conv_bn(2 * i + 1)
                point_w, point_b = _fold_bn(conv.weight.detach().float().cpu(), bn)
                dilated = _RingLayer(conv_w, b_w, k, d)
                # Index of the residual within the dilated layer's window (oldest first):
                # the newest input when causal, the centre one otherwise.
                residual_index = dilated.length - 1 if self.causal else dilated.length // 2
                self._blocks.append((dilated, point_w[:, :, 0].contiguous(), point_b.contiguous(), residual_index))
            self._shrink_w = model.shrink.weight.detach().float().cpu()[:, :, 0].contiguous()
            self._shrink_b = (
                model.shrink.bias.detach().float().cpu().contiguous()
                if model.shrink.bias is not None
                else torch.zeros(self._shrink_w.shape[0])
            )
        self.reset()

    def reset(self) -> None:
        """Forget the track: the next valid frame starts a new one (edge-padded)."""
        self._last_input: torch.Tensor | None = None
        self._frame = -1
        self._frames_held = 0

    @property
    def started(self) -> bool:
        """True once the current track has had a valid input."""
        return self._last_input is not None

    def _step(self, x: torch.Tensor, fill: bool) -> torch.Tensor:
        # One frame is a chain of small matrix–vector products: torch's intra-op threads only
        # add synchronisation, and on a pinned or busy core they cost 20× (measured: 147 vs
        # 7.6 ms per synthetic env step on one core). Run it on one thread, then restore.
        threads = torch.get_num_threads()
        if threads == 1:
            return self._step_one_thread(x, fill)
        torch.set_num_threads(1)
        try:
            return self._step_one_thread(x, fill)
        finally:
            torch.set_num_threads(threads)

    @torch.no_grad()
    def _step_one_thread(self, x: torch.Tensor, fill: bool) -> torch.Tensor:
        # `fill` starts a track: each buffer is filled with its (time-constant) input.
        def feed(layer: _RingLayer, value: torch.Tensor) -> None:
            (layer.fill if fill else layer.push)(value)

        feed(self._expand, x)
        h = torch.relu(self._expand.apply())
        for dilated, point_w, point_b, residual_index in self._blocks:
            feed(dilated, h)
            residual = dilated.window()[residual_index]
            h = residual + torch.relu(torch.addmv(point_b, point_w, torch.relu(dilated.apply())))
        out = torch.addmv(self._shrink_b, self._shrink_w, h)
        if self.residual_2d:
            # The output frame's own input is output_lag pushes old (the newest when causal).
            if fill:
                self._inputs.clear()
                self._inputs.extend([x] * (self.output_lag + 1))
            else:
                self._inputs.append(x)
            out = out.view(self.num_joints_out, self.out_features)
            out[:, 3:5] += self._inputs[0].view(self.num_joints_out, 2)
            out = out.view(-1)
        return out

    def push(self, keypoints_2d_normalised: ArrayLike | None) -> StreamingOutput:
        """Feed one camera frame; get the lifted pose for it (or ``output_lag`` frames back).

        Args:
            keypoints_2d_normalised: (J_in, in_features) 2D joints of this frame in
                normalised image coordinates (see :func:`normalise_keypoints`), or None
                when the detector found no diver (the last valid input is held).

        Returns:
            :class:`StreamingOutput` with ``pose`` (J_out, out_features).
        """
        self._frame += 1
        if keypoints_2d_normalised is None:
            if self._last_input is None:
                nan_pose = np.full((self.num_joints_out, self.out_features), np.nan, dtype=np.float32)
                return StreamingOutput(nan_pose, True, 0, self._frame)
            self._frames_held += 1
            x, held, fill = self._last_input, True, False
        else:
            arr = np.asarray(keypoints_2d_normalised, dtype=np.float32)
            if arr.shape != (self.num_joints_in, self.in_features):
                raise ValueError(
                    f"StreamingLifter.push takes ({self.num_joints_in}, {self.in_features}) normalised 2D joints "
                    f"(or None for a missed detection), got shape {arr.shape}"
                )
            if not np.all(np.isfinite(arr)):
                raise ValueError(
                    "StreamingLifter.push got non-finite 2D joints; pass None when the detector found nothing"
                )
            x = torch.from_numpy(arr.reshape(-1).copy())
            fill = self._last_input is None
            self._last_input = x
            self._frames_held = 0
            held = False
        pose = self._step(x, fill).reshape(self.num_joints_out, self.out_features).numpy().copy()
        return StreamingOutput(pose, held, self._frames_held, self._frame)


def normalise_keypoints(pixels: ArrayLike, intrinsics: PinholeCamera) -> NDArray[np.float64]:
    """Pixels (…, 16, 2) → normalised image coordinates ((u − cx)/fx, (v − cy)/fy).

    The lifter's input is camera-independent this way: one model serves any image size
    and field of view. Uses :func:`diverfollow.camera.normalise_pixels` (OpenCV pixel convention).
    """
    uv = np.asarray(pixels, dtype=np.float64)
    if uv.ndim < 2 or uv.shape[-2:] != (NUM_JOINTS, 2):
        raise ValueError(f"normalise_keypoints takes pixels of shape (..., {NUM_JOINTS}, 2), got {uv.shape}")
    return normalise_pixels(uv, intrinsics)


def denormalise_keypoints(normalised: ArrayLike, intrinsics: PinholeCamera) -> NDArray[np.float64]:
    """Normalised image coordinates (…, 16, 2) → pixels (u, v) = (x·fx + cx, y·fy + cy).

    The inverse of :func:`normalise_keypoints`, for the lifter's refined-2D output
    (channels 3:5), which PnP takes in pixels together with K.
    """
    xy = np.asarray(normalised, dtype=np.float64)
    if xy.ndim < 2 or xy.shape[-2:] != (NUM_JOINTS, 2):
        raise ValueError(f"denormalise_keypoints takes coordinates of shape (..., {NUM_JOINTS}, 2), got {xy.shape}")
    return pixels_from_normalised(xy, intrinsics)


def mpjpe(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean per-joint position error: mean over all joints and frames of ‖p̂ − p‖ (metres).

    Args:
        predicted, target: (…, J, 3) root-relative 3D joints.
    """
    if predicted.shape != target.shape or predicted.shape[-1] != 3:
        raise ValueError(
            f"mpjpe takes two (..., J, 3) tensors of equal shape, got {tuple(predicted.shape)} and {tuple(target.shape)}"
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
    if pred_3d.shape != target_3d.shape or pred_3d.shape[-2:] != (len(PARENTS), 3):
        raise ValueError(
            f"bone_length_loss takes two (..., {len(PARENTS)}, 3) tensors of one shape, "
            f"got {tuple(pred_3d.shape)} and {tuple(target_3d.shape)}"
        )
    child, parent = _BONES[:, 0], _BONES[:, 1]
    pred_len = torch.linalg.vector_norm(pred_3d[..., child, :] - pred_3d[..., parent, :], dim=-1)
    true_len = torch.linalg.vector_norm(target_3d[..., child, :] - target_3d[..., parent, :], dim=-1)
    return (pred_len - true_len).abs().mean()


class StreamingTiming(NamedTuple):
    """Median wall time per frame (ms) of the streaming step and of a full-window forward."""

    streaming_ms: float
    window_ms: float
    speedup: float
    threads: int


def time_streaming_step(
    channels: int = 1024,
    filter_widths: Sequence[int] = (3, 3, 3, 3, 3),
    repeats: int = 50,
    threads: int = 1,
    seed: int = 0,
) -> StreamingTiming:
    """Time :meth:`StreamingLifter.push` against recomputing the whole window (eval mode).

    Both are measured on ``threads`` torch threads (restored afterwards); the window
    forward is the single-output strided form on one window of receptive_field frames,
    the cheapest way to recompute. Returns medians over ``repeats`` calls.
    """
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(seed)
        model = TemporalLifter(channels=channels, filter_widths=filter_widths).eval()
        stream = StreamingLifter(model)
        rng = np.random.default_rng(seed)
        frames = rng.normal(scale=0.3, size=(repeats + 5, model.num_joints_in, model.in_features)).astype(np.float32)
        for f in frames[:5]:
            stream.push(f)
        stream_times = []
        for f in frames[5:]:
            start = time.perf_counter()
            stream.push(f)
            stream_times.append(time.perf_counter() - start)
        window = torch.from_numpy(
            rng.normal(scale=0.3, size=(1, model.receptive_field, model.num_joints_in, model.in_features)).astype(
                np.float32
            )
        )
        window_times = []
        with torch.no_grad():
            model.forward_strided(window)
            for _ in range(repeats):
                start = time.perf_counter()
                model.forward_strided(window)
                window_times.append(time.perf_counter() - start)
    finally:
        torch.set_num_threads(previous_threads)
    s_ms = 1e3 * statistics.median(stream_times)
    w_ms = 1e3 * statistics.median(window_times)
    return StreamingTiming(s_ms, w_ms, w_ms / s_ms, threads)


if __name__ == "__main__":
    print(time_streaming_step())
