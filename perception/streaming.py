"""Exact frame-by-frame inference of a trained :class:`~diverfollow.perception.lifter.TemporalLifter`.

:class:`StreamingLifter` runs the model one camera frame at a time with per-layer ring
buffers (BatchNorm folded into the convolutions), so the cost of a frame does not depend
on the receptive field; its output equals the full-sequence form in eval mode over the
same (edge-padded) history up to float32 rounding. :func:`time_streaming_step` measures
it against recomputing the whole window (``python -m diverfollow.bench`` reports it).

Inputs are 2D joints in normalised image coordinates
(:func:`diverfollow.camera.normalise_pixels`); outputs are the model's (J_out,
out_features) channels: root-relative 3D joints in metres in the OpenCV camera axes, then
the refined 2D joints in normalised image coordinates.
"""

from __future__ import annotations

import statistics
import time
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from diverfollow.perception.lifter import TemporalLifter

__all__ = ["StreamingLifter", "StreamingOutput", "StreamingTiming", "time_streaming_step"]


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
            for i, (k, d) in enumerate(zip(model.filter_widths[1:], model.dilations, strict=True)):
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
                normalised image coordinates (see :func:`diverfollow.camera.normalise_pixels`), or None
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
