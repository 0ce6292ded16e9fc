"""The lifter weights file: its format, how it is written, and the one safe way to read it.

A weights file is **data, never code**. It is a ``torch.save`` archive of plain values
(dicts, lists, strings, numbers) and tensors, and every read goes through
:func:`read_weights`, which unpickles with ``torch.load(..., weights_only=True)``: an archive
that names any other Python object (a crafted pickle that would run a command or write a
file) is refused before anything in it runs. Nothing in the package calls ``torch.load``
elsewhere.

Layout (``format`` = :data:`WEIGHTS_FORMAT`)::

    format               "diverfollow.videopose5ch/1"
    model_config         TemporalLifter keyword arguments (MODEL_CONFIG_KEYS)
    state_dict           {name: tensor} of the model
    receptive_field      frames one output sees (the product of the filter widths)
    input_normalisation  INPUT_NORMALISATION: the input convention the model was trained on
    output_layout        OUTPUT_LAYOUT
    camera_rate_hz       the camera rate (Hz) of the training data: the only rate to run it at
    training             what the run that wrote it recorded (command, figures, wall time,
                         device, lineage: the earlier runs it was fine-tuned from, oldest first)

A training checkpoint (the training command's ``last.pt``) is a weights file with the run's
state added (options, optimiser, schedule, history, the best epoch's weights, wall time;
:func:`~diverfollow.perception.train_lifter.read_checkpoint`), read the same way.

A file that cannot be used — missing, empty, truncated, not a torch archive, holding
objects other than plain data, of another format, with missing fields or tensors that do
not fit its ``model_config``, trained at another camera rate — raises
:class:`WeightsFileError` (a ValueError) naming the file and what is wrong, in one line.
"""

from __future__ import annotations

import io
import math
import os
import pickle
import re
import warnings
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from diverfollow.io import write_atomic
from diverfollow.perception.lifter import TemporalLifter

__all__ = [
    "INPUT_NORMALISATION",
    "MODEL_CONFIG_KEYS",
    "OUTPUT_LAYOUT",
    "WEIGHTS_FORMAT",
    "WeightsFileError",
    "check_resume_options",
    "check_state_dict",
    "load_lifter",
    "model_config",
    "read_weights",
    "save_weights",
    "training_lineage",
    "weights_payload",
]

#: Identifies a lifter weights file; bumped when its layout changes.
WEIGHTS_FORMAT = "diverfollow.videopose5ch/1"
#: The lifter's input convention, stored in the file so a loader cannot mistake it.
INPUT_NORMALISATION = "normalised image coordinates ((u - cx)/fx, (v - cy)/fy), OpenCV pixel convention"
OUTPUT_LAYOUT = "(16, 5): root-relative camera-frame 3D (x, y, z) in m, then refined 2D (u, v) normalised"
MODEL_CONFIG_KEYS = (
    "num_joints_in", "in_features", "num_joints_out", "out_features", "filter_widths", "channels", "dropout", "causal",
    "residual_2d",
)  # fmt: skip
#: model_config keys that files written before them lack, with the value those files mean.
MODEL_CONFIG_DEFAULTS = {"residual_2d": False}
#: Fields every weights file has.
REQUIRED_FIELDS = ("model_config", "state_dict", "camera_rate_hz", "input_normalisation")
#: What ``torch.load`` raises for a damaged or refused archive (several unrelated types).
TORCH_LOAD_ERRORS = (
    pickle.UnpicklingError, RuntimeError, EOFError, ValueError, TypeError, KeyError, AttributeError, IndexError,
    OSError, UnicodeDecodeError, zipfile.BadZipFile,
)  # fmt: skip


#: What writes a lifter weights file (the remedy a read error names).
TRAIN_COMMAND = "python -m diverfollow.perception.train_lifter"


class WeightsFileError(ValueError):
    """A weights file that cannot be used (the lifter's here; the detector's shares it).

    ``str(error)`` is one line: ``<kind> '<path>': <what is wrong>``.

    Attributes:
        path: the file.
        problem: what is wrong with it (and, where there is one, what to do).
        kind: what the file was meant to be ("lifter weights", "detector weights").
    """

    def __init__(self, path: str | Path, problem: str, kind: str = "lifter weights") -> None:
        self.path = Path(path)
        self.problem = problem
        self.kind = kind
        super().__init__(f"{kind} {str(path)!r}: {problem}")


# --------------------------------------------------------------------------- writing
def model_config(model: TemporalLifter, dropout: float) -> dict[str, Any]:
    """The ``model_config`` entry of ``model``: the keyword arguments that rebuild it."""
    return {
        "num_joints_in": model.num_joints_in,
        "in_features": model.in_features,
        "num_joints_out": model.num_joints_out,
        "out_features": model.out_features,
        "filter_widths": list(model.filter_widths),
        "channels": model.channels,
        "dropout": dropout,
        "causal": model.causal,
        "residual_2d": model.residual_2d,
    }


def weights_payload(
    state_dict: dict[str, torch.Tensor], config: dict[str, Any], camera_rate_hz: float, training: dict[str, Any]
) -> dict[str, Any]:
    """The contents of a weights file (module docstring), tensors copied to the CPU.

    Args:
        state_dict: the model's tensors.
        config: :func:`model_config` of the model.
        camera_rate_hz: the frame rate (Hz) of the training data.
        training: what the run records about itself (plain values only).
    """
    return {
        "format": WEIGHTS_FORMAT,
        "model_config": config,
        "state_dict": {k: v.detach().cpu().clone() for k, v in state_dict.items()},
        "receptive_field": math.prod(config["filter_widths"]),
        "input_normalisation": INPUT_NORMALISATION,
        "output_layout": OUTPUT_LAYOUT,
        "camera_rate_hz": float(camera_rate_hz),
        "training": training,
    }


def save_weights(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` (:func:`weights_payload`, optionally with more plain entries) atomically, mode 0644.

    Raises:
        ValueError: the payload holds an object that :func:`read_weights` would refuse
            (anything but tensors and plain values), so no file is written that cannot be read.
    """
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getvalue()
    try:
        torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except TORCH_LOAD_ERRORS as exc:
        raise ValueError(f"weights payload for {str(path)!r} holds more than tensors and plain values: "
                         f"{_unpickling_problem(exc)}") from None  # fmt: skip
    write_atomic(Path(path), data)
    os.chmod(path, 0o644)  # a shipped file, readable by all (the temporary file was private)


# --------------------------------------------------------------------------- reading
def _unpickling_problem(exc: BaseException, kind: str = "lifter weights", remedy: str = TRAIN_COMMAND) -> str:
    """What a refused or failed ``torch.load`` means, in one line, without torch's advice.

    torch's message for a refused object suggests re-running with ``weights_only=False``,
    which would run whatever the file contains: it never reaches the user.
    """
    text = str(exc)
    refused = re.search(r"Unsupported global: GLOBAL ([\w.]+)", text)
    if refused:
        return (
            f"refused: it holds a pickled Python object ({refused.group(1)}), not only tensors and plain values; "
            f"a weights file is data and is never loaded as code (use a file written by {remedy})"
        )
    if isinstance(exc, pickle.UnpicklingError) or "weights_only" in text.lower():
        return f"refused: its pickle is not plain tensors and values (corrupt, or not a {kind} file)"
    first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    return f"corrupt torch archive ({type(exc).__name__}: {first[:160]})"


def read_weights(
    path: str | Path,
    expected_format: str = WEIGHTS_FORMAT,
    required_fields: tuple[str, ...] = REQUIRED_FIELDS,
    kind: str = "lifter weights",
    remedy: str = TRAIN_COMMAND,
) -> dict[str, Any]:
    """Read a weights file safely (tensors and plain values only) and check its format and fields.

    The one reader of every weights file in the package: the defaults are the lifter's, and
    :mod:`~diverfollow.perception.detector_weights` passes the detector's.

    Args:
        path: the ``.pt`` file.
        expected_format: the ``format`` entry the file must have.
        required_fields: entries it must have.
        kind: what the file is, for the error messages.
        remedy: the command that writes such a file, for the error messages.

    Returns:
        The file's contents (module docstring), tensors on the CPU.

    Raises:
        WeightsFileError: no such file, empty, truncated or not a torch archive, refused
            content (a pickled object other than tensors and plain values), another
            format, or a missing field.
    """
    path = Path(path)
    if not path.exists():
        raise WeightsFileError(path, "no such file", kind)
    if not path.is_file():
        raise WeightsFileError(path, "not a file", kind)
    size = path.stat().st_size
    if size == 0:
        raise WeightsFileError(path, f"empty file (0 bytes); re-run {remedy} or restore the file", kind)
    # torch.save writes a zip archive whose directory is at its end: a truncated copy loses it.
    if not zipfile.is_zipfile(path):
        raise WeightsFileError(
            path, f"not a readable torch file: not a torch.save archive ({size} bytes: truncated, or another kind "
            f"of file); re-run {remedy} or restore the file", kind,
        )  # fmt: skip
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's pickle-protocol notes say nothing about this file's use
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except TORCH_LOAD_ERRORS as exc:
        problem = _unpickling_problem(exc, kind, remedy)
        raise WeightsFileError(path, f"not a readable torch file: {problem}", kind) from None
    if not isinstance(payload, dict) or payload.get("format") != expected_format:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise WeightsFileError(path, f"expected format {expected_format!r}, found {found!r}", kind)
    for key in required_fields:
        if key not in payload:
            raise WeightsFileError(path, f"missing field {key!r}", kind)
    return payload


def check_resume_options(
    path: str | Path, theirs: Any, ours: dict[str, Any], may_differ: Sequence[str], kind: str
) -> None:
    """Refuse a resume whose options (``ours``, a training command's option fields) differ from the
    checkpoint's (``theirs``) in a field outside ``may_differ`` (those that change no result).

    Raises:
        WeightsFileError: one line naming every differing option as its flag, here and there.
    """
    if not isinstance(theirs, dict):
        raise WeightsFileError(path, f"its options are a {type(theirs).__name__}, expected a dict", kind)
    changed = [f"--{k.replace('_', '-')} {ours[k]!r} here, {theirs.get(k)!r} there"
               for k in ours if k not in may_differ and theirs.get(k) != ours[k]]  # fmt: skip
    if changed:
        raise WeightsFileError(path, f"--resume needs the checkpoint's options ({'; '.join(changed)})", kind)


def training_lineage(path: str | Path) -> list[dict[str, Any]]:
    """The training runs behind a weights file, oldest first: its own ``lineage`` and then itself.

    Each entry has ``command`` and ``wall_seconds`` (and ``device`` where the run recorded
    it). Files written before the lineage was recorded give only their own run (their card
    names the run before it).

    Raises:
        WeightsFileError: as :func:`read_weights`, or a ``training`` entry that is not a dict.
    """
    training = read_weights(path).get("training", {})
    if not isinstance(training, dict):
        raise WeightsFileError(path, f"field 'training' is a {type(training).__name__}, expected a dict")
    own: dict[str, Any] = {
        "command": training.get("command") or "(command not recorded in that file)",
        "wall_seconds": float(training.get("wall_seconds", math.nan)),
    }
    if "device" in training:
        own["device"] = training["device"]
    return [*training.get("lineage", []), own]


def check_state_dict(
    path: str | Path, model: torch.nn.Module, state: object, kind: str = "lifter weights"
) -> dict[str, torch.Tensor]:
    """Check that ``state`` (a file's ``state_dict``) fits ``model`` exactly: names, shapes, finite values.

    Returns:
        ``state``, now known to be a dict of tensors that ``model.load_state_dict`` takes.

    Raises:
        WeightsFileError: not a dict, missing or unexpected tensors, a wrong shape, or
            non-finite values (the message says which, in ``kind``'s terms).
    """
    if not isinstance(state, dict):
        raise WeightsFileError(path, f"state_dict is a {type(state).__name__}, not a dict", kind)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise WeightsFileError(
            path, f"state_dict does not match model_config: missing {missing[:5]}{'…' if len(missing) > 5 else ''}, "
            f"unexpected {unexpected[:5]}{'…' if len(unexpected) > 5 else ''}", kind,
        )  # fmt: skip
    for key, tensor in expected.items():
        value = state[key]
        if not isinstance(value, torch.Tensor) or value.shape != tensor.shape:
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            problem = f"tensor {key!r} has shape {shape}, model_config needs {tuple(tensor.shape)}"
            raise WeightsFileError(path, problem, kind)
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise WeightsFileError(path, f"tensor {key!r} holds non-finite values", kind)
    return state


def load_lifter(path: str | Path, camera_rate_hz: float | None = None) -> TemporalLifter:
    """Rebuild a trained lifter from a weights file, in eval mode, after checking every part of it.

    Args:
        path: the ``videopose5ch_<config>.pt`` file.
        camera_rate_hz: if given, the rate (Hz) the caller runs the camera at; it must equal
            the training rate stored in the file (a temporal model is rate-specific).

    Raises:
        WeightsFileError: as :func:`read_weights`, or another input convention, a
            camera-rate mismatch, a config that cannot build a model, or
            missing/unexpected/wrongly shaped/non-finite tensors.
    """
    payload = read_weights(path)
    config = payload["model_config"]
    if isinstance(config, dict):
        config = {**MODEL_CONFIG_DEFAULTS, **config}
    missing_config = [k for k in MODEL_CONFIG_KEYS if not isinstance(config, dict) or k not in config]
    if missing_config:
        raise WeightsFileError(path, f"model_config lacks {missing_config}")
    if payload["input_normalisation"] != INPUT_NORMALISATION:
        raise WeightsFileError(
            path, f"input convention {payload['input_normalisation']!r} is not this code's {INPUT_NORMALISATION!r}"
        )
    rate = float(payload["camera_rate_hz"])
    if camera_rate_hz is not None and not math.isclose(rate, camera_rate_hz, rel_tol=1e-6):
        raise WeightsFileError(
            path, f"trained at {rate:g} Hz but the camera runs at {camera_rate_hz:g} Hz; "
            "the lifter's training rate must equal the camera rate (retrain with --camera-rate-hz)",
        )  # fmt: skip
    try:
        model = TemporalLifter(**{k: config[k] for k in MODEL_CONFIG_KEYS})
    except (TypeError, ValueError) as exc:
        raise WeightsFileError(path, f"bad model_config ({exc})") from None
    model.load_state_dict(check_state_dict(path, model, payload["state_dict"]))
    return model.eval()
