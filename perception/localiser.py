"""The person localiser: where in the whole camera frame the diver is, or that there is none.

It serves acquisition and re-acquisition: when the crop tracker
(:mod:`~diverfollow.perception.crop_tracker`) has no box to follow, the localiser looks at
the whole frame, and the keypoint detector then runs on the box it returns.

**Input.** The frame is letterboxed (:class:`Letterbox`: scaled with its aspect kept,
area-averaged, centred, black bars) to ``input_width × input_height`` px (160×120 by
default: a 640×480 frame exactly at a quarter, no bars), normalised per channel as the
keypoint net's crops (:data:`~diverfollow.perception.detector_net.INPUT_MEAN`/``INPUT_STD``).

**Network** (:class:`LocaliserNet`): the keypoint net's HRNet building blocks
(:class:`~diverfollow.perception.detector_net.BasicBlock`,
:class:`~diverfollow.perception.detector_net.FusionModule`) on a rectangular frame::

    stem:       conv3×3(3 → 16, stride 2) + BN + ReLU, conv3×3(16 → w0, stride 2) + BN + ReLU, 1 basic block
    transition: conv3×3(w0 → w1, stride 2) + BN + ReLU (stride 8)
    module ×M:  HRNet fusion modules (one basic block per branch, then exchange)
    head:       conv3×3(w0 → w0) + ReLU, conv1×1(w0 → 3) at stride 4 (40×30 cells at 160×120)

CenterNet-style output (Zhou et al., "Objects as Points", 2019), three channels per cell:
0 the logit of the diver-centre heatmap (sigmoid: a Gaussian of σ = ``sigma`` cells at the
centre of the diver's box, trained with CenterNet's penalty-reduced focal loss), 1–2 the
log of the box's width and height in input pixels, read at the peak.

**Decoding** (:func:`decode_localiser`): the centre is the heatmap's DARK sub-pixel peak
(:func:`~diverfollow.perception.heatmap_decoding.decode_heatmaps`, the keypoint decoder),
the confidence its sigmoid value; the box is centre ± size/2, mapped back to frame pixels
and clipped to the frame (a box is never outside the image). Below ``min_confidence`` the
answer is *no diver* (None): an empty frame, or water too murky to see the diver in, gives
None rather than a wrong box. :data:`DEFAULT_MIN_CONFIDENCE` (0.5) stands until a training
run calibrates the threshold on held-out frames and stores it in the weights file.

Boxes are (x0, y0, x1, y1) in the dataset's pixel-edge coordinates (``box_px``: a pixel
(c, r) covers [c − ½, c + ½] × [r − ½, r + ½]), the tight box of the diver's visible pixels.

Speed, measured on the 2-core development machine while other jobs shared it (torch CPU, 1
thread, batch 1, 640×480 frame, default widths (24, 48) and 2 modules: 157,763 parameters):
5.6–5.9 ms per ``locate`` call, letterboxing and decoding included; widths (16, 32): 4.1 ms.
Training runs at ~60–95 frames/s at batch 32 on one thread. Two threads were no faster
there (the other core was busy); measure again on an idle machine.

The weights file (:func:`save_localiser_weights`, :func:`load_localiser`) is data, read only
through the project's safe reader (:func:`~diverfollow.perception.lifter_weights.read_weights`),
format :data:`LOCALISER_WEIGHTS_FORMAT`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from diverfollow.geometry import FloatArray
from diverfollow.perception.detector_net import BN_MOMENTUM, INPUT_MEAN, INPUT_STD, BasicBlock, FusionModule
from diverfollow.perception.heatmap_decoding import decode_heatmaps, heatmap_to_crop
from diverfollow.perception.lifter_weights import WeightsFileError, check_state_dict, read_weights, save_weights

__all__ = [
    "DEFAULT_MIN_CONFIDENCE",
    "DEFAULT_SIGMA",
    "LOCALISER_STRIDE",
    "LOCALISER_WEIGHTS_FORMAT",
    "Letterbox",
    "LoadedLocaliser",
    "LocatedDiver",
    "Localiser",
    "LocaliserNet",
    "box_iou",
    "clip_box",
    "decode_localiser",
    "load_localiser",
    "localiser_config",
    "localiser_payload",
    "normalise_frames",
    "save_localiser_weights",
]

#: Input pixels per output cell.
LOCALISER_STRIDE = 4
#: Gaussian sigma (output cells) of the centre heatmap's targets, and DARK's kernel.
DEFAULT_SIGMA = 1.5
#: Heatmap peak below which ``locate`` says "no diver" until a training run calibrates it.
DEFAULT_MIN_CONFIDENCE = 0.5
#: Identifies a localiser weights file; bumped when its layout changes.
LOCALISER_WEIGHTS_FORMAT = "diverfollow.localiser/1"
LOCALISER_CONFIG_KEYS = ("input_width", "input_height", "widths", "num_modules")
KIND = "localiser weights"
TRAIN_COMMAND = "python -m diverfollow.perception.train_localiser"
REQUIRED_FIELDS = ("model_config", "state_dict", "input_normalisation", "stride", "sigma", "min_confidence")
#: Output channels: centre logit, log box width, log box height (input px).
OUTPUT_CHANNELS = 3


# --------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class Letterbox:
    """The map from a frame to the localiser's input: uniform scale, centred, black bars.

    A point (u, v) of the frame (OpenCV convention, pixel centres at integers; box edges
    are points too) goes to ``scale·(u + ½) − ½ + offset_x`` (and the same in v), which is
    what an area resize by ``scale`` does to pixel centres.

    Attributes:
        frame_width, frame_height: the frame (px).
        input_width, input_height: the network input (px).
        scale: input px per frame px.
        offset_x, offset_y: the bars' width left and top (input px).
    """

    frame_width: int
    frame_height: int
    input_width: int
    input_height: int
    scale: float
    offset_x: int
    offset_y: int

    @classmethod
    def fit(cls, frame_width: int, frame_height: int, input_width: int, input_height: int) -> Letterbox:
        """The letterbox of a ``frame_width × frame_height`` frame into the input (aspect kept, centred)."""
        for name, value in (("frame_width", frame_width), ("frame_height", frame_height),
                            ("input_width", input_width), ("input_height", input_height)):  # fmt: skip
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"letterbox {name} must be a positive integer (px), got {value!r}")
        scale = min(input_width / frame_width, input_height / frame_height)
        width, height = cls._scaled(frame_width, frame_height, scale)
        return cls(int(frame_width), int(frame_height), int(input_width), int(input_height), float(scale),
                   (input_width - width) // 2, (input_height - height) // 2)  # fmt: skip

    @staticmethod
    def _scaled(width: int, height: int, scale: float) -> tuple[int, int]:
        return max(1, round(width * scale)), max(1, round(height * scale))

    def apply(self, frame_rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The (input_height, input_width, 3) uint8 input image of ``frame_rgb`` (area resize, black bars)."""
        frame = np.asarray(frame_rgb)
        if frame.dtype != np.uint8 or frame.shape != (self.frame_height, self.frame_width, 3):
            raise ValueError(f"localiser frame must be ({self.frame_height}, {self.frame_width}, 3) uint8 RGB, "
                             f"got {frame.shape} {frame.dtype}")  # fmt: skip
        width, height = self._scaled(self.frame_width, self.frame_height, self.scale)
        resized = cv2.resize(np.ascontiguousarray(frame), (width, height), interpolation=cv2.INTER_AREA)
        if (width, height) == (self.input_width, self.input_height):
            return np.asarray(resized, dtype=np.uint8)
        out = np.zeros((self.input_height, self.input_width, 3), dtype=np.uint8)
        out[self.offset_y : self.offset_y + height, self.offset_x : self.offset_x + width] = resized
        return out

    def to_input(self, points_px: ArrayLike) -> FloatArray:
        """Frame points (…, 2) → input points."""
        points = np.asarray(points_px, dtype=np.float64)
        return self.scale * (points + 0.5) - 0.5 + np.array([self.offset_x, self.offset_y], dtype=np.float64)

    def to_frame(self, points_in: ArrayLike) -> FloatArray:
        """Input points (…, 2) → frame points: the exact inverse of :meth:`to_input`."""
        points = np.asarray(points_in, dtype=np.float64)
        return (points + 0.5 - np.array([self.offset_x, self.offset_y], dtype=np.float64)) / self.scale - 0.5

    def box_to_input(self, box_px: ArrayLike) -> FloatArray:
        """A frame box (…, 4) (x0, y0, x1, y1) → the input box."""
        box = np.asarray(box_px, dtype=np.float64)
        return self.to_input(box.reshape(*box.shape[:-1], 2, 2)).reshape(box.shape)

    def box_to_frame(self, box_in: ArrayLike) -> FloatArray:
        """An input box (…, 4) → the frame box."""
        box = np.asarray(box_in, dtype=np.float64)
        return self.to_frame(box.reshape(*box.shape[:-1], 2, 2)).reshape(box.shape)


def clip_box(box_px: ArrayLike, width: int, height: int) -> FloatArray:
    """``box_px`` (…, 4) clipped to a ``width × height`` image's edges [−½, width − ½] × [−½, height − ½]."""
    box = np.asarray(box_px, dtype=np.float64)
    low = np.array([-0.5, -0.5, -0.5, -0.5])
    high = np.array([width - 0.5, height - 0.5, width - 0.5, height - 0.5])
    return np.clip(box, low, high)


def box_iou(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Intersection over union of boxes (…, 4) (x0, y0, x1, y1), broadcast; 0 where either is NaN or empty."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    width = np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0])
    height = np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1])
    inter = np.clip(width, 0.0, None) * np.clip(height, 0.0, None)

    def area(x: FloatArray) -> FloatArray:
        return np.clip(x[..., 2] - x[..., 0], 0.0, None) * np.clip(x[..., 3] - x[..., 1], 0.0, None)

    union = area(a) + area(b) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return np.where(np.isfinite(iou), iou, 0.0)


def normalise_frames(images: NDArray[np.uint8]) -> NDArray[np.float32]:
    """(N, H, W, 3) uint8 RGB → (N, 3, H, W) float32, (intensity/255 − mean[c]) / std[c] as the keypoint net's crops."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[3] != 3:
        raise ValueError(f"localiser images must be (N, H, W, 3) uint8 RGB, got {images.shape} {images.dtype}")
    offset = np.asarray(INPUT_MEAN, dtype=np.float32) * 255.0
    scale = np.asarray(INPUT_STD, dtype=np.float32) * 255.0
    return np.ascontiguousarray(((images.astype(np.float32) - offset) / scale).transpose(0, 3, 1, 2))


# --------------------------------------------------------------------------- network
def _conv_bn_relu(c_in: int, c_out: int, stride: int) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(c_out, momentum=BN_MOMENTUM), nn.ReLU()]  # fmt: skip


class LocaliserNet(nn.Module):
    """The localiser's CenterNet-style network on HRNet blocks (module docstring).

    Args:
        input_width, input_height: the letterboxed input (px); multiples of 8.
        widths: channels of the two branches (stride 4 and 8).
        num_modules: HRNet fusion modules.
    """

    def __init__(self, input_width: int = 160, input_height: int = 120, widths: Sequence[int] = (24, 48),
                 num_modules: int = 2) -> None:  # fmt: skip
        super().__init__()
        widths = tuple(int(w) for w in widths)
        if len(widths) != 2 or min(widths) < 1:
            raise ValueError(f"localiser.widths must be two positive integers (stride-4 and stride-8 branch), "
                             f"got {widths!r}")  # fmt: skip
        multiple = 2 * LOCALISER_STRIDE
        for name, value in (("input_width", input_width), ("input_height", input_height)):
            if not (isinstance(value, (int, np.integer)) and value >= multiple and value % multiple == 0):
                raise ValueError(f"localiser.{name} must be a positive multiple of {multiple} px, got {value!r}")
        if not (isinstance(num_modules, (int, np.integer)) and num_modules >= 1):
            raise ValueError(f"localiser.num_modules must be an integer >= 1, got {num_modules!r}")
        self.input_width, self.input_height = int(input_width), int(input_height)
        self.widths = widths
        self.num_modules = int(num_modules)
        self.stride = LOCALISER_STRIDE
        self.output_size = (self.input_height // self.stride, self.input_width // self.stride)
        self.stem = nn.Sequential(*_conv_bn_relu(3, 16, 2), *_conv_bn_relu(16, widths[0], 2), BasicBlock(widths[0]))
        self.transition = nn.Sequential(*_conv_bn_relu(widths[0], widths[1], 2))
        self.fusion = nn.ModuleList(FusionModule(widths, 1) for _ in range(self.num_modules))
        self.head = nn.Sequential(
            nn.Conv2d(widths[0], widths[0], 3, padding=1), nn.ReLU(), nn.Conv2d(widths[0], OUTPUT_CHANNELS, 1)
        )
        # CenterNet's prior: the centre logit starts at sigmoid⁻¹(0.01), so the empty cells'
        # focal loss does not swamp the first steps.
        last = self.head[-1]
        assert isinstance(last, nn.Conv2d) and last.bias is not None
        with torch.no_grad():
            last.bias.zero_()
            last.bias[0] = -math.log(99.0)

    @property
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) normalised frames → (N, 3, H/4, W/4): centre logit, log width, log height (input px)."""
        expected = (3, self.input_height, self.input_width)
        shape_ok = isinstance(x, torch.Tensor) and x.ndim == 4 and tuple(x.shape[1:]) == expected
        if not (shape_ok and x.is_floating_point()):
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"localiser input must be a float tensor of shape (N, {', '.join(map(str, expected))}) "
                             f"(normalise_frames of letterboxed frames), got {shape}")  # fmt: skip
        high = self.stem(x)
        branches = [high, self.transition(high)]
        for module in self.fusion:
            branches = module(branches)
        return self.head(branches[0])


# --------------------------------------------------------------------------- decoding
class LocatedDiver(NamedTuple):
    """Where the localiser sees the diver.

    Attributes:
        box_px: (4,) (x0, y0, x1, y1) frame px, pixel edges, inside the frame.
        confidence: the centre heatmap's peak in [0, 1].
        centre_px: (2,) the box centre the heatmap put (frame px).
    """

    box_px: FloatArray
    confidence: float
    centre_px: FloatArray


def _sigmoid(x: NDArray[np.floating]) -> FloatArray:
    return np.asarray(0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, dtype=np.float64))))


def decode_localiser(
    output: ArrayLike, letterbox: Letterbox, min_confidence: float = DEFAULT_MIN_CONFIDENCE,
    sigma: float = DEFAULT_SIGMA,
) -> list[LocatedDiver | None]:  # fmt: skip
    """The diver (or None) of each frame from the network's output (module docstring: decoding).

    Args:
        output: (N, 3, h, w) raw network output.
        letterbox: the frames' letterbox.
        min_confidence: heatmap peak below which a frame has no diver.
        sigma: the centre targets' sigma (cells), DARK's kernel.
    """
    out = np.asarray(output, dtype=np.float64)
    if out.ndim != 4 or out.shape[1] != OUTPUT_CHANNELS:
        raise ValueError(f"localiser output must be (N, {OUTPUT_CHANNELS}, h, w), got {out.shape}")
    heat = _sigmoid(out[:, 0])
    decoded = decode_heatmaps(heat, sigma=sigma)
    h, w = heat.shape[1:]
    found: list[LocatedDiver | None] = []
    for i in range(out.shape[0]):
        confidence = float(decoded.confidence[i])
        if not confidence >= min_confidence:
            found.append(None)
            continue
        cell = np.clip(np.rint(decoded.keypoints_hm[i]).astype(int), 0, [w - 1, h - 1])
        size_in = np.exp(np.clip(out[i, 1:3, cell[1], cell[0]], -3.0, 8.0))
        centre_in = heatmap_to_crop(decoded.keypoints_hm[i], LOCALISER_STRIDE)
        box_in = np.concatenate([centre_in - size_in / 2, centre_in + size_in / 2])
        box = clip_box(letterbox.box_to_frame(box_in), letterbox.frame_width, letterbox.frame_height)
        if box[2] <= box[0] or box[3] <= box[1]:
            found.append(None)
            continue
        found.append(LocatedDiver(box, confidence, letterbox.to_frame(centre_in)))
    return found


class Localiser:
    """The person localiser run by PyTorch on the CPU: ``locate(frame) -> LocatedDiver | None``.

    Args:
        model: the network (put in eval mode).
        min_confidence: heatmap peak below which a frame has no diver (:data:`DEFAULT_MIN_CONFIDENCE`).
        sigma: the centre targets' sigma (cells).
        num_threads: torch intra-op threads to set (None: leave torch's setting).
    """

    name = "localiser-torch"

    def __init__(self, model: LocaliserNet, min_confidence: float = DEFAULT_MIN_CONFIDENCE,
                 sigma: float = DEFAULT_SIGMA, num_threads: int | None = None) -> None:  # fmt: skip
        if not (0.0 <= min_confidence <= 1.0):
            raise ValueError(f"localiser min_confidence must be in [0, 1], got {min_confidence!r}")
        self.model = model.eval()
        self.min_confidence = float(min_confidence)
        self.sigma = float(sigma)
        self._letterboxes: dict[tuple[int, int], Letterbox] = {}
        if num_threads is not None:
            torch.set_num_threads(num_threads)

    @classmethod
    def from_weights(cls, path: str | Path, num_threads: int | None = None) -> Localiser:
        """The localiser of a weights file (checked; threshold and sigma as the file records them).

        Raises:
            WeightsFileError: the file cannot be used (one line naming it and the problem).
        """
        loaded = load_localiser(path)
        return cls(loaded.model, loaded.min_confidence, loaded.sigma, num_threads)

    def letterbox_for(self, width: int, height: int) -> Letterbox:
        """The letterbox of a ``width × height`` frame (cached per size)."""
        key = (int(width), int(height))
        if key not in self._letterboxes:
            self._letterboxes[key] = Letterbox.fit(*key, self.model.input_width, self.model.input_height)
        return self._letterboxes[key]

    def raw_output(self, frames_rgb: Sequence[NDArray[np.uint8]]) -> tuple[FloatArray, Letterbox]:
        """The network's (N, 3, h, w) output on frames of one size, and their letterbox."""
        if not frames_rgb:
            raise ValueError("localiser needs at least one frame")
        first = np.asarray(frames_rgb[0])
        if first.ndim != 3:
            raise ValueError(f"localiser frame must be an (H, W, 3) uint8 RGB image, got shape {first.shape}")
        letterbox = self.letterbox_for(first.shape[1], first.shape[0])
        inputs = normalise_frames(np.stack([letterbox.apply(f) for f in frames_rgb]))
        with torch.inference_mode():
            out = self.model(torch.from_numpy(inputs)).numpy()
        return out.astype(np.float64), letterbox

    def locate_batch(self, frames_rgb: Sequence[NDArray[np.uint8]]) -> list[LocatedDiver | None]:
        """:meth:`locate` for several frames of one size in one network call."""
        out, letterbox = self.raw_output(frames_rgb)
        return decode_localiser(out, letterbox, self.min_confidence, self.sigma)

    def locate(self, frame_rgb: NDArray[np.uint8]) -> LocatedDiver | None:
        """The diver's box in ``frame_rgb`` ((H, W, 3) uint8 RGB), or None: no diver seen."""
        return self.locate_batch([frame_rgb])[0]


# --------------------------------------------------------------------------- weights file
class LoadedLocaliser(NamedTuple):
    """A localiser rebuilt from its weights file: the net (eval mode), sigma, threshold and training record."""

    model: LocaliserNet
    sigma: float
    min_confidence: float
    training: dict[str, Any]


def localiser_config(model: LocaliserNet) -> dict[str, Any]:
    """The ``model_config`` entry of ``model``: the keyword arguments that rebuild it."""
    return {"input_width": model.input_width, "input_height": model.input_height, "widths": list(model.widths),
            "num_modules": model.num_modules}  # fmt: skip


def localiser_payload(
    model: LocaliserNet, sigma: float, min_confidence: float, training: dict[str, Any]
) -> dict[str, Any]:
    """The contents of a localiser weights file, tensors copied to the CPU.

    Layout (``format`` = :data:`LOCALISER_WEIGHTS_FORMAT`): ``model_config``
    (LocaliserNet keyword arguments), ``state_dict``, ``input_normalisation`` (mean, std),
    ``stride`` (input px per cell), ``sigma`` (cells), ``min_confidence`` (the no-diver
    threshold), ``training`` (the run's record: plain values).
    """
    return {
        "format": LOCALISER_WEIGHTS_FORMAT,
        "model_config": localiser_config(model),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "input_normalisation": {"mean": list(INPUT_MEAN), "std": list(INPUT_STD)},
        "stride": model.stride,
        "sigma": float(sigma),
        "min_confidence": float(min_confidence),
        "training": training,
    }


def save_localiser_weights(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` (:func:`localiser_payload`, optionally with more plain entries) atomically, mode 0644."""
    save_weights(path, payload)


def load_localiser(path: str | Path) -> LoadedLocaliser:
    """Rebuild a trained localiser from its weights file (safe read, every part checked), in eval mode.

    Raises:
        WeightsFileError: unreadable or refused file, another format, missing fields, another
            input normalisation or stride, a sigma or threshold out of range, a bad config,
            or tensors that do not fit it: one line, ``localiser weights '<path>': <problem>``.
    """
    payload = read_weights(path, LOCALISER_WEIGHTS_FORMAT, REQUIRED_FIELDS, KIND, TRAIN_COMMAND)
    config = payload["model_config"]
    if not isinstance(config, dict) or any(k not in config for k in LOCALISER_CONFIG_KEYS):
        raise WeightsFileError(path, f"model_config {config!r} lacks some of {list(LOCALISER_CONFIG_KEYS)}", KIND)
    normalisation = payload["input_normalisation"]
    ours = {"mean": list(INPUT_MEAN), "std": list(INPUT_STD)}
    if not isinstance(normalisation, dict) or {k: normalisation.get(k) for k in ours} != ours:
        raise WeightsFileError(path, f"input normalisation {normalisation!r} is not this code's {ours!r}", KIND)
    if payload["stride"] != LOCALISER_STRIDE:
        raise WeightsFileError(path, f"stride {payload['stride']!r}, but this code's net has {LOCALISER_STRIDE}", KIND)
    sigma, threshold = payload["sigma"], payload["min_confidence"]
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise WeightsFileError(path, f"sigma must be a positive number of cells, got {sigma!r}", KIND)
    if not (isinstance(threshold, (int, float)) and 0.0 <= threshold <= 1.0):
        raise WeightsFileError(path, f"min_confidence must be in [0, 1], got {threshold!r}", KIND)
    try:
        model = LocaliserNet(**{k: config[k] for k in LOCALISER_CONFIG_KEYS})
    except (TypeError, ValueError) as exc:
        raise WeightsFileError(path, f"bad model_config ({exc})", KIND) from None
    model.load_state_dict(check_state_dict(path, model, payload["state_dict"], KIND))
    training = payload.get("training", {})
    return LoadedLocaliser(model.eval(), float(sigma), float(threshold), training if isinstance(training, dict) else {})
