"""Shared pieces of the command-line tools: options dataclasses → argparse (atomic writes: :mod:`diverfollow.io`).

A command's options are one dataclass whose fields are made with :func:`option` (a
default, a help line, and optionally choices, repetition or a flag name);
:func:`parse_options` builds the parser from it. The glue is hand-written rather than a
dataclass-to-CLI library because it is short, needs no dependency, and keeps every flag
exactly as documented (``--set k=v`` repeated, ``--flag`` booleans, custom flag names).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from typing import Any, TypeVar

T = TypeVar("T")


def option(
    default: Any, doc: str, *, choices: tuple[Any, ...] | None = None, repeat: bool = False, flag: str | None = None
) -> Any:
    """A dataclass field that is also a CLI option (``--name``, help text ``doc``).

    ``choices`` restricts the value; ``repeat`` makes a list option given once per value
    (``--set a=1 --set b=2``; its default is empty); ``flag`` replaces the ``--name``
    derived from the field name. A boolean whose default is true gets ``--no-name`` too.
    """
    metadata = {"doc": doc, "choices": choices, "repeat": repeat, "flag": flag}
    if repeat:
        return dataclasses.field(default_factory=list, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def command_name(cls: type) -> str:
    """How a user runs the command whose options are ``cls``: ``python -m <module>``.

    A module run with ``python -m`` is ``__main__``; its import name comes from its spec.
    """
    module = cls.__module__
    if module == "__main__":
        spec = getattr(sys.modules["__main__"], "__spec__", None)
        module = spec.name if spec is not None else module
    return f"python -m {module}"


def _help(doc: str, default: Any) -> str:
    # An empty or absent default says nothing: no "(default: )".
    if default is None or default == "" or default == []:
        return doc
    return f"{doc} (default: {default})"


def build_parser(cls: type, description: str, epilog: str = "") -> argparse.ArgumentParser:
    """The argparse parser of the options dataclass ``cls`` (one ``--flag`` per field)."""
    parser = argparse.ArgumentParser(
        prog=command_name(cls), description=description.replace("``", ""), epilog=epilog,  # docstrings' RST quotes
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    for f in dataclasses.fields(cls):
        meta = f.metadata
        flag = meta.get("flag") or "--" + f.name.replace("_", "-")
        if meta.get("repeat"):
            parser.add_argument(flag, dest=f.name, action="append", default=[], help=meta["doc"])
        elif isinstance(f.default, bool):
            if f.default:  # switchable off: --name / --no-name (argparse adds "(default: True)")
                parser.add_argument(
                    flag, dest=f.name, action=argparse.BooleanOptionalAction, default=True, help=meta["doc"]
                )
            else:
                parser.add_argument(flag, dest=f.name, action="store_true", default=False, help=meta["doc"])
        else:
            kind = type(f.default) if f.default is not None else str
            parser.add_argument(
                flag, dest=f.name, type=kind, default=f.default, choices=meta.get("choices"),
                help=_help(meta["doc"], f.default),
            )  # fmt: skip
    return parser


def parse_options(cls: type[T], argv: list[str] | None, description: str, epilog: str = "") -> T:
    """Parse ``argv`` (``sys.argv[1:]`` if None) into the options dataclass ``cls``.

    A bad flag or value exits with argparse's usage line and message (status 2).
    """
    return cls(**vars(build_parser(cls, description, epilog).parse_args(argv)))


def error_exit(error: BaseException) -> SystemExit:
    """The one-line ``error: ...`` exit of a command for ``error`` (raise it ``from None``: no traceback).

    Our errors carry their whole message in ``args[0]``; an :class:`OSError` is told as
    "<file>: <reason>".
    """
    if isinstance(error, OSError) and error.strerror:
        message = f"{error.filename}: {error.strerror}" if error.filename else error.strerror
    else:
        message = str(error.args[0]) if error.args else type(error).__name__
    return SystemExit(f"error: {message}")


def parse_integers(text: str) -> tuple[int, ...]:
    """A comma-separated list of integers (``"32,64"``), or ``()`` when it is not one (the caller says why)."""
    try:
        return tuple(int(item) for item in text.split(","))
    except ValueError:
        return ()


def parse_floats(text: str) -> tuple[float, ...]:
    """A comma-separated list of finite numbers (``"1.5,12"``), or ``()`` when it is not one (the caller says why)."""
    try:
        values = tuple(float(item) for item in text.split(","))
    except ValueError:
        return ()
    return values if all(math.isfinite(v) for v in values) else ()
