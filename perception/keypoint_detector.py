"""Pluggable 2D keypoint detectors: the interface the perception stack calls, and the torch and ONNX adapters.

The stack asks a detector one thing per camera frame: given the RGB frame and the box
where the diver is expected (from the localiser or the previous estimate; None for
none), where are the 16 joints (Human3.6M 16-joint order, DESIGN Skeleton) in full-frame
pixels, and how sure is it of each. That is :class:`KeypointDetector`; any object with
its attributes and ``detect`` method plugs in (a user's own detector included), and
returns a :class:`KeypointDetection`. Joints below the detector's ``min_confidence`` are
*missing*: :meth:`KeypointDetection.keypoints_or_nan` gives them as NaN, which is what
:meth:`~diverfollow.perception.pipeline.PerceptionPipeline.push` takes.

Two implementations of top-down heatmap detectors share one front and back end
(:class:`HeatmapKeypointDetector`: crop with :class:`~diverfollow.perception.heatmap_decoding.CropTransform`,
normalise, run, DARK-decode, map back to the frame; with ``flip_test`` the heatmaps are
averaged with those of the mirrored crop, its left and right joints swapped back, as HRNet
tests) and differ in what runs the network:

* :class:`TorchKeypointDetector` — our :class:`~diverfollow.perception.detector_net.HeatmapNet`
  (``from_weights`` loads a weights file safely), run by onnxruntime (``engine="onnxruntime"``,
  the default: the network exported to ONNX in memory when the detector is built; on this
  project's 2-core CPU it ran the stage-5 network 1.8–2.1× faster than PyTorch, same heatmaps
  to 5e-7) or by PyTorch itself (``engine="torch"``: the live model, for training's
  validation while the weights change);
* :class:`OnnxKeypointDetector` — any ONNX heatmap model run by onnxruntime. The model contract: input
  ``(N, 3, S, S)`` float32 RGB crops normalised as :func:`~diverfollow.perception.detector_net.normalise_crops`
  does (or as the model's ``diverfollow.input_mean``/``input_std`` metadata says), output
  ``(N, 16, S/stride, S/stride)`` heatmaps whose peak is the joint's confidence, heatmap
  pixel k centred on crop pixel stride·k + (stride − 1)/2. :func:`export_onnx` writes our
  network in that form, with the metadata (it needs the optional ``onnx`` extra:
  ``pip install 'diverfollow[onnx]'``).
"""

from __future__ import annotations

import importlib
import json
import tempfile
import warnings
from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from diverfollow.geometry import FloatArray
from diverfollow.io import write_atomic
from diverfollow.machine import available_cores
from diverfollow.perception.detector_net import INPUT_MEAN, INPUT_STD, HeatmapNet, normalise_crops
from diverfollow.perception.detector_weights import load_detector
from diverfollow.perception.heatmap_decoding import (
    DEFAULT_MARGIN,
    DEFAULT_MIN_CONFIDENCE,
    DEFAULT_SIGMA,
    CropTransform,
    decode_heatmaps,
    heatmap_to_crop,
    missing_joints,
)
from diverfollow.skeleton import FLIP_PERMUTATION, JOINT_NAMES, NUM_JOINTS

__all__ = [
    "ENGINES",
    "ONNX_FORMAT",
    "HeatmapKeypointDetector",
    "KeypointDetection",
    "KeypointDetector",
    "OnnxKeypointDetector",
    "TorchKeypointDetector",
    "export_onnx",
]

#: ``diverfollow.format`` metadata of an ONNX file written by :func:`export_onnx`.
ONNX_FORMAT = "diverfollow.heatmap-detector-onnx/1"
#: The opset :func:`export_onnx` writes (onnxruntime runs it on every platform it ships for).
ONNX_OPSET = 17
#: How to get each package the ONNX paths import: onnxruntime is a dependency (it runs our
#: detector), onnx the optional ``onnx`` extra (writing ONNX files).
_INSTALL_HINTS = {
    "onnxruntime": "it is one of diverfollow's dependencies: reinstall them (pip install -e .) or pip install "
                   "onnxruntime",
    "onnx": "install the optional dependency: pip install 'diverfollow[onnx]'",
}


class KeypointDetection(NamedTuple):
    """One frame's 2D joints.

    Attributes:
        keypoints_px: (16, 2) joint locations (u, v) in full-frame pixels (OpenCV
            convention: pixel centres at integers), always finite, even where missing.
        confidence: (16,) per-joint confidence in [0, 1] (the heatmap peak for ours).
        missing: (16,) True where the confidence is below the detector's threshold: the
            joint was not found, and its location must not be used.
        box_px: (x0, y0, x1, y1) the box the crop was cut around (px), or None where the
            whole frame was searched.
    """

    keypoints_px: FloatArray
    confidence: FloatArray
    missing: NDArray[np.bool_]
    box_px: FloatArray | None

    def keypoints_or_nan(self) -> FloatArray:
        """(16, 2) pixels with NaN rows for missing joints: the pipeline's input."""
        return np.where(self.missing[:, None], np.nan, self.keypoints_px)

    @property
    def num_found(self) -> int:
        """Joints not missing."""
        return int(np.count_nonzero(~self.missing))


@runtime_checkable
class KeypointDetector(Protocol):
    """What the perception stack needs of a 2D keypoint detector.

    Attributes:
        name: a short label for reports and benchmarks.
        min_confidence: confidence below which a joint is reported missing.
    """

    name: str
    min_confidence: float

    def detect(self, frame_rgb: NDArray[np.uint8], box_px: ArrayLike | None = None) -> KeypointDetection:
        """The 16 joints of the diver in ``frame_rgb``.

        Args:
            frame_rgb: (H, W, 3) uint8 RGB camera frame.
            box_px: (x0, y0, x1, y1) where the diver is expected, in frame pixels (it may
                reach outside the frame); None: search the whole frame.

        Returns:
            :class:`KeypointDetection` in frame pixels.
        """
        ...


def _check_frame(frame_rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    frame = np.asarray(frame_rgb)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3 or min(frame.shape[:2]) < 1:
        raise ValueError(f"frame_rgb must be an (H, W, 3) uint8 RGB image, got {frame.shape} {frame.dtype}")
    return frame


class HeatmapKeypointDetector(ABC):
    """A top-down heatmap detector: crop → normalise → heatmaps (subclass) → DARK → frame pixels.

    Args:
        input_size: side of the network's square input crop (px).
        stride: crop pixels per heatmap pixel.
        name: label for reports.
        sigma: the training targets' Gaussian sigma (heatmap px), DARK's modulation kernel.
        min_confidence: heatmap peak below which a joint is missing.
        margin: crop side over the box's longer side.
        input_mean: per-channel RGB mean of [0, 1] intensities the network expects.
        input_std: per-channel RGB standard deviation.
        flip_test: average each crop's heatmaps with its mirror image's (left and right joints
            swapped back): twice the network's work, a steadier estimate.
    """

    def __init__(
        self,
        input_size: int,
        stride: int,
        name: str,
        sigma: float = DEFAULT_SIGMA,
        min_confidence: float = DEFAULT_MIN_CONFIDENCE,
        margin: float = DEFAULT_MARGIN,
        input_mean: Sequence[float] = INPUT_MEAN,
        input_std: Sequence[float] = INPUT_STD,
        flip_test: bool = False,
    ) -> None:
        if not (0.0 <= min_confidence <= 1.0):
            raise ValueError(f"min_confidence must be in [0, 1], got {min_confidence!r}")
        if not (margin >= 1.0):
            raise ValueError(f"margin must be >= 1 (the crop holds the whole box), got {margin!r}")
        self.input_size = int(input_size)
        self.stride = int(stride)
        self.name = name
        self.sigma = float(sigma)
        self.min_confidence = float(min_confidence)
        self.margin = float(margin)
        self.input_mean = tuple(float(m) for m in input_mean)
        self.input_std = tuple(float(s) for s in input_std)
        self.flip_test = bool(flip_test)

    @abstractmethod
    def heatmaps(self, crops: NDArray[np.float32]) -> NDArray[np.float32]:
        """(N, 16, S/stride, S/stride) heatmaps of (N, 3, S, S) normalised crops."""

    def transform_for(
        self, frame_shape: tuple[int, ...], box_px: ArrayLike | None, rotation_rad: float = 0.0
    ) -> CropTransform:
        """The crop transform for a frame of ``frame_shape`` and a box (None: the whole frame), turned by
        ``rotation_rad`` about the box centre (:meth:`CropTransform.from_box`).

        Raises:
            ValueError: a rotation that is not a finite number, or one asked of the whole frame.
        """
        if not np.isfinite(rotation_rad):
            raise ValueError(f"crop rotation_rad must be a finite angle (rad), got {rotation_rad!r}")
        if box_px is None:
            if rotation_rad != 0.0:
                raise ValueError(f"a crop rotation ({rotation_rad!r} rad) needs a box: the whole frame is not turned")
            return CropTransform.full_frame(frame_shape[1], frame_shape[0], self.input_size)
        return CropTransform.from_box(box_px, self.input_size, margin=self.margin, rotation_rad=float(rotation_rad))

    def detect(
        self, frame_rgb: NDArray[np.uint8], box_px: ArrayLike | None = None, rotation_rad: float = 0.0
    ) -> KeypointDetection:
        """The 16 joints in ``frame_rgb`` (:meth:`KeypointDetector.detect`).

        ``rotation_rad`` turns the crop about the box centre (:meth:`CropTransform.from_box`):
        the network sees the diver turned counter-clockwise by that angle, and the joints come
        back in frame pixels. :mod:`~diverfollow.perception.crop_orientation` chooses it so that
        a rolled diver is seen level, as the training crops mostly show him.
        """
        return self.detect_batch([frame_rgb], [box_px], [rotation_rad])[0]

    def detect_batch(
        self,
        frames_rgb: Sequence[NDArray[np.uint8]],
        boxes_px: Sequence[ArrayLike | None],
        rotations_rad: Sequence[float] | None = None,
    ) -> list[KeypointDetection]:
        """:meth:`detect` for several frames (or several boxes or crop rotations in one frame) in one network call."""
        if len(frames_rgb) != len(boxes_px):
            raise ValueError(f"detect_batch needs one box (or None) per frame, got {len(frames_rgb)} frames "
                             f"and {len(boxes_px)} boxes")  # fmt: skip
        turns = [0.0] * len(boxes_px) if rotations_rad is None else list(rotations_rad)
        if len(turns) != len(boxes_px):
            raise ValueError(f"detect_batch needs one crop rotation per frame, got {len(frames_rgb)} frames "
                             f"and {len(turns)} rotations")  # fmt: skip
        if not frames_rgb:
            return []
        frames = [_check_frame(f) for f in frames_rgb]
        transforms = [self.transform_for(f.shape, b, r) for f, b, r in zip(frames, boxes_px, turns, strict=True)]
        crops = np.stack([t.crop(f) for t, f in zip(transforms, frames, strict=True)])
        normalised = normalise_crops(crops, self.input_mean, self.input_std)
        if self.flip_test:  # the mirrored crops in the same call; heatmap column k mirrors to S/stride - 1 - k
            normalised = np.concatenate([normalised, np.ascontiguousarray(normalised[..., ::-1])])
        heatmaps = np.asarray(self.heatmaps(normalised))
        expected = (len(normalised), NUM_JOINTS, self.input_size // self.stride, self.input_size // self.stride)
        if heatmaps.shape != expected:
            raise ValueError(f"detector {self.name!r} returned heatmaps of shape {heatmaps.shape}, expected {expected}")
        if self.flip_test:
            mirrored = heatmaps[len(frames) :, list(FLIP_PERMUTATION), :, ::-1]
            heatmaps = 0.5 * (heatmaps[: len(frames)] + mirrored)
        decoded = decode_heatmaps(heatmaps, sigma=self.sigma)
        points_crop = heatmap_to_crop(decoded.keypoints_hm, self.stride)
        results = []
        for i, (transform, box) in enumerate(zip(transforms, boxes_px, strict=True)):
            confidence = np.clip(decoded.confidence[i], 0.0, 1.0)
            results.append(KeypointDetection(
                transform.to_image(points_crop[i]), confidence, missing_joints(confidence, self.min_confidence),
                None if box is None else np.asarray(box, dtype=np.float64),
            ))  # fmt: skip
        return results


#: What runs our network in :class:`TorchKeypointDetector`.
ENGINES: tuple[str, ...] = ("onnxruntime", "torch")


class TorchKeypointDetector(HeatmapKeypointDetector):
    """Our :class:`~diverfollow.perception.detector_net.HeatmapNet` on the CPU, run by onnxruntime or PyTorch.

    With ``engine="onnxruntime"`` the network, as it is when the detector is built, is
    exported to ONNX in memory (PyTorch's TorchScript exporter: the ``onnx`` package is not
    needed) and run by an onnxruntime session; later changes to ``model`` do not reach it.
    ``engine="torch"`` runs ``model`` itself. Both give the same heatmaps to float32 rounding.

    Args:
        model: the network (put in eval mode here).
        sigma, min_confidence, margin, flip_test: as :class:`HeatmapKeypointDetector`.
        num_threads: intra-op threads: torch's to set (None: leave torch's setting), and
            onnxruntime's session (None: the cores this process may run on, ``available_cores``; torch's
            setting, fixed when torch was imported, would run two threads on a process later pinned to one
            core, each waiting on the other).
        engine: "onnxruntime" (default) or "torch" (:data:`ENGINES`).

    Raises:
        ValueError: an unknown engine, or a network onnxruntime cannot run.
    """

    def __init__(
        self,
        model: HeatmapNet,
        sigma: float = DEFAULT_SIGMA,
        min_confidence: float = DEFAULT_MIN_CONFIDENCE,
        margin: float = DEFAULT_MARGIN,
        num_threads: int | None = None,
        flip_test: bool = False,
        engine: str = "onnxruntime",
    ) -> None:
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        super().__init__(model.input_size, model.stride, f"heatmapnet-{engine}", sigma, min_confidence, margin,
                         flip_test=flip_test)  # fmt: skip
        self.model = model.eval()
        self.engine = engine
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self._threads = num_threads if num_threads is not None else available_cores()
        self._session: Any = None
        self._start_session()

    def _start_session(self) -> None:
        if self.engine == "onnxruntime":
            self._session = _onnx_session(_onnx_bytes(self.model), self._threads, "our HeatmapNet")
            self._input_name = self._session.get_inputs()[0].name

    def __getstate__(self) -> dict[str, Any]:
        """Copies and pickles (gymnasium's env checks deep-copy the env's arguments) leave the session out ..."""
        return {key: value for key, value in self.__dict__.items() if key != "_session"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        """... and start their own from the copied network."""
        self.__dict__.update(state)
        self._session = None
        self._start_session()

    @classmethod
    def from_weights(
        cls, path: str | Path, margin: float = DEFAULT_MARGIN, num_threads: int | None = None,
        flip_test: bool | None = None, engine: str = "onnxruntime",
    ) -> TorchKeypointDetector:  # fmt: skip
        """The detector of a weights file (safe load; sigma, threshold and flip test as the file records them;
        ``flip_test`` True or False overrides the file's; ``engine`` as the constructor).

        Raises:
            WeightsFileError: the file cannot be used (one line naming it and the problem).
        """
        loaded = load_detector(path)
        flip = loaded.flip_test if flip_test is None else flip_test
        return cls(loaded.model, loaded.sigma, loaded.min_confidence, margin, num_threads, flip_test=flip,
                   engine=engine)  # fmt: skip

    def heatmaps(self, crops: NDArray[np.float32]) -> NDArray[np.float32]:
        if self._session is not None:
            (out,) = self._session.run(None, {self._input_name: np.ascontiguousarray(crops, dtype=np.float32)})
            return np.asarray(out, dtype=np.float32)
        with torch.inference_mode():
            return self.model(torch.from_numpy(crops)).numpy()


def _onnx_session(model: str | bytes, num_threads: int, what: str) -> Any:
    """An onnxruntime CPU session of an ONNX file path or serialised model; ValueError naming ``what`` if it fails."""
    ort = _require("onnxruntime")
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(num_threads)
    options.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(model, sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own unrelated types for bad files
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"ONNX detector {what}: onnxruntime cannot load it ({first})") from None


def _onnx_bytes(model: HeatmapNet) -> bytes:
    """``model`` in eval mode as a serialised ONNX graph (dynamic batch), its train/eval mode restored after."""
    was_training = model.training
    model.eval()
    example = torch.zeros(1, 3, model.input_size, model.input_size)
    try:
        with warnings.catch_warnings(), tempfile.TemporaryDirectory(prefix="diverfollow-onnx-") as scratch:
            # The TorchScript exporter (no onnxscript needed) is deprecated in favour of the
            # torch.export one; tracing notes on the shape check at the model's door say nothing.
            warnings.simplefilter("ignore")
            raw = Path(scratch) / "model.onnx"
            torch.onnx.export(
                model, (example,), raw, dynamo=False, opset_version=ONNX_OPSET,
                input_names=["crops"], output_names=["heatmaps"],
                dynamic_axes={"crops": {0: "batch"}, "heatmaps": {0: "batch"}},
            )  # fmt: skip
            return raw.read_bytes()
    finally:
        model.train(was_training)


def _require(module: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ImportError(f"the detector needs the {module} package, which is not installed; "
                          f"{_INSTALL_HINTS[module]}") from None  # fmt: skip


class OnnxKeypointDetector(HeatmapKeypointDetector):
    """An ONNX heatmap model (module docstring: the contract) run by onnxruntime on the CPU.

    The input size and stride come from the model's input and output shapes; the input
    normalisation, sigma and flip test from its ``diverfollow.*`` metadata where it has them
    (:func:`export_onnx` writes them), our defaults otherwise.

    Args:
        path: the ``.onnx`` file.
        min_confidence, margin: as :class:`HeatmapKeypointDetector`.
        num_threads: onnxruntime intra-op threads (None: the cores this process may run on, as
            :class:`TorchKeypointDetector`).
        sigma: overrides the model's metadata (None: the metadata's, else DEFAULT_SIGMA).
        flip_test: overrides the model's metadata (None: the metadata's, else off).

    Raises:
        ImportError: onnxruntime is not installed (the message says how to install it).
        ValueError: no such file, not a model onnxruntime can load, or shapes that break the contract.
    """

    def __init__(
        self,
        path: str | Path,
        min_confidence: float = DEFAULT_MIN_CONFIDENCE,
        margin: float = DEFAULT_MARGIN,
        num_threads: int | None = None,
        sigma: float | None = None,
        flip_test: bool | None = None,
    ) -> None:
        path = Path(path)
        if not path.is_file():
            _require("onnxruntime")  # a missing runtime is said first
            raise ValueError(f"ONNX detector {str(path)!r}: no such file")
        session = _onnx_session(str(path), num_threads if num_threads is not None else available_cores(),
                                repr(str(path)))
        inputs, outputs = session.get_inputs(), session.get_outputs()
        if len(inputs) != 1 or len(outputs) < 1:
            raise ValueError(f"ONNX detector {str(path)!r}: expected one input and a heatmap output, got "
                             f"{len(inputs)} inputs and {len(outputs)} outputs")  # fmt: skip
        in_shape, out_shape = list(inputs[0].shape), list(outputs[0].shape)
        if (len(in_shape) != 4 or in_shape[1] != 3 or not isinstance(in_shape[2], int) or in_shape[2] != in_shape[3]
                or len(out_shape) != 4 or out_shape[1] != NUM_JOINTS or not isinstance(out_shape[2], int)
                or in_shape[2] % out_shape[2] != 0):  # fmt: skip
            raise ValueError(
                f"ONNX detector {str(path)!r}: input {in_shape} and output {out_shape} break the contract "
                f"(N, 3, S, S) -> (N, {NUM_JOINTS}, S/stride, S/stride) with a fixed S"
            )
        meta = session.get_modelmeta().custom_metadata_map
        super().__init__(
            in_shape[2], in_shape[2] // out_shape[2], f"onnx:{path.name}",
            sigma if sigma is not None else float(meta.get("diverfollow.sigma", DEFAULT_SIGMA)),
            min_confidence, margin,
            json.loads(meta["diverfollow.input_mean"]) if "diverfollow.input_mean" in meta else INPUT_MEAN,
            json.loads(meta["diverfollow.input_std"]) if "diverfollow.input_std" in meta else INPUT_STD,
            meta.get("diverfollow.flip_test") == "true" if flip_test is None else flip_test,
        )  # fmt: skip
        self.path = path
        self.session = session
        self._input_name = inputs[0].name
        self._output_name = outputs[0].name

    def heatmaps(self, crops: NDArray[np.float32]) -> NDArray[np.float32]:
        (out,) = self.session.run([self._output_name], {self._input_name: crops})
        return np.asarray(out, dtype=np.float32)


def export_onnx(model: HeatmapNet, path: str | Path, sigma: float = DEFAULT_SIGMA, flip_test: bool = False) -> None:
    """Write ``model`` as an ONNX heatmap model (the contract in the module docstring), atomically.

    Batch size is dynamic; the crop size is the model's ``input_size``. The metadata records
    the format (:data:`ONNX_FORMAT`), input normalisation, stride, sigma, whether it is run
    with the flip test, and the joint order.
    The model's train/eval mode is restored afterwards.

    Raises:
        ImportError: onnx is not installed (the message says how to install it).
    """
    onnx = _require("onnx")
    proto = onnx.load_model_from_string(_onnx_bytes(model))
    metadata = {
        "diverfollow.format": ONNX_FORMAT,
        "diverfollow.input_mean": json.dumps(list(INPUT_MEAN)),
        "diverfollow.input_std": json.dumps(list(INPUT_STD)),
        "diverfollow.stride": str(model.stride),
        "diverfollow.sigma": repr(float(sigma)),
        "diverfollow.flip_test": "true" if flip_test else "false",
        "diverfollow.joints": json.dumps(list(JOINT_NAMES)),
    }
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    write_atomic(Path(path), proto.SerializeToString())
