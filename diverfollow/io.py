"""Files on disk: atomic writes that respect the umask, and output paths checked before a run.

Every file the project writes goes through :func:`write_atomic`: a temporary file in the
target's folder, then a rename, so a reader never sees a half-written file and an
interrupted run leaves the previous file intact. The temporary file is created 0600 by
:func:`tempfile.mkstemp`; it is given the mode that the user's umask says for a new file
before the rename, so reports are as readable as any other file the user writes.
"""

from __future__ import annotations

import json
import os
import pickle
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np


class OutputPathError(ValueError):
    """An output path that cannot be written: raised before any work starts."""


def _umask() -> int:
    # os.umask has no read-only form: set and restore.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename: never half-written.

    The file gets mode ``0o666 & ~umask``, as ``open(path, "w")`` would give it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path | str, payload: Any) -> None:
    """Write ``payload`` as indented JSON (NaN refused: it is not JSON) atomically."""
    write_atomic(path, (json.dumps(payload, indent=2, sort_keys=False, allow_nan=False) + "\n").encode())


def read_json(path: Path | str, kind: str, expected_format: str) -> dict[str, Any]:
    """The JSON object of a file written with a ``"format"`` key; ValueError naming ``kind`` and the file.

    The one-line errors read ``<kind> '<path>': no such file`` / ``not a readable JSON file
    (...)`` / ``expected format '<expected_format>', found ...``.
    """
    where = str(path)
    try:
        payload = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"{kind} {where!r}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{kind} {where!r}: not a readable JSON file ({exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != expected_format:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"{kind} {where!r}: expected format {expected_format!r}, found {found!r}")
    return payload


def _nearest_existing(path: Path) -> Path:
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    return probe


def _check_can_create_in(folder: Path, path: Path, field: str) -> None:
    """Files can be created in ``folder`` or, where it does not exist yet, its nearest existing ancestor."""
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise OutputPathError(f"{field} {str(path)!r} cannot be created: {str(base)!r} is a file, not a folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise OutputPathError(f"{field} {str(path)!r} is not writable: no write permission on {str(base)!r}")
    try:  # the permission bits do not tell for root, read-only mounts or ACLs: try it
        with tempfile.TemporaryFile(dir=base, prefix=".write-probe-"):
            pass
    except OSError as error:
        raise OutputPathError(
            f"{field} {str(path)!r} is not writable: cannot create a file in {str(base)!r} ({error.strerror})"
        ) from None


def check_output_dir(path: Path | str, field: str) -> Path:
    """Check that ``path`` is, or can be created as, a writable folder; raise :class:`OutputPathError`.

    Nothing is left behind: the check creates and removes a temporary file in ``path``
    or its nearest existing ancestor. ``field`` names the option in the message (``--out``).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{field} must be a folder, got {str(path)!r}, which is an existing file")
    _check_can_create_in(path, path, field)
    return path


def check_output_file(path: Path | str, field: str) -> Path:
    """Check that the file ``path`` can be written (created or replaced); raise :class:`OutputPathError`.

    Nothing is left behind (see :func:`check_output_dir`).
    """
    path = Path(path)
    if path.is_dir():
        raise OutputPathError(f"{field} must be a file path, got {str(path)!r}, which is a folder")
    _check_can_create_in(path.parent, path, field)
    return path


#: The only globals a pickled numpy object array of dicts and arrays needs (both numpy
#: module layouts: ``numpy.core`` before 2.0, ``numpy._core`` after).
_NUMPY_PICKLE_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {(module, name) for module in ("numpy.core.multiarray", "numpy._core.multiarray")
     for name in ("_reconstruct", "scalar")}
    | {("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict"),
       ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer")}
)


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """An unpickler that builds numpy arrays, dicts, lists and scalars, and refuses every other global."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _NUMPY_PICKLE_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refused: the file asks for the Python object {module}.{name}")


def load_npz_object(path: Path | str, key: str, *, missing_ok: bool = False) -> Any:
    """The pickled object stored under ``key`` in the ``.npz`` file ``path``, unpickled safely.

    ``numpy.load(..., allow_pickle=True)`` runs whatever a crafted file asks for; this reads
    the member's ``.npy`` header with numpy and unpickles its body with an unpickler that
    admits only numpy arrays, dtypes and plain containers (the payload of files such as
    VideoPose3D's ``data_3d_h36m.npz``). Returns a 0-d object array's item, else the array;
    ``None`` for a missing ``key`` when ``missing_ok``. Raises ``ValueError`` naming the file
    and the problem.
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            members = {name.removesuffix(".npy"): name for name in archive.namelist()}
            if key not in members:
                if missing_ok:
                    return None
                raise ValueError(f"{str(path)!r} has no key {key!r} (keys: {sorted(members)})")
            with archive.open(members[key]) as handle:
                version = np.lib.format.read_magic(handle)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read_header(handle)
                if not dtype.hasobject:
                    array = np.lib.format.read_array(archive.open(members[key]), allow_pickle=False)
                else:
                    array = _NumpyOnlyUnpickler(handle).load()
    except (OSError, zipfile.BadZipFile, EOFError, pickle.UnpicklingError, AttributeError, ImportError) as exc:
        raise ValueError(f"{str(path)!r}: not a readable .npz file ({exc})") from None
    if not isinstance(array, np.ndarray):
        raise ValueError(f"{str(path)!r}: member {key!r} is not an array")
    if dtype.hasobject and array.shape != shape:
        array = array.reshape(shape)
    return array.item() if array.dtype.hasobject and array.shape == () else array
