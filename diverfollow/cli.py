"""Shared pieces of the command-line tools: options dataclasses → argparse (atomic writes: :mod:`diverfollow.io`)."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")


def option(default: Any, doc: str, *, choices: tuple[Any, ...] | None = None, repeat: bool = False, flag: str | None = None) -> Any:
    """A dataclass field that is also a CLI option (``--name``, help text ``doc``)."""
    metadata = {"doc": doc, "choices": choices, "repeat": repeat, "flag": flag}
    if repeat:
        return dataclasses.field(default_factory=list, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def parse_options(cls: type[T], argv: list[str] | None, description: str, epilog: str = "") -> T:
    """Parse ``argv`` into the options dataclass ``cls`` (one ``--flag`` per field)."""
    parser = argparse.ArgumentParser(
        description=description, epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        meta = f.metadata
        flag = meta.get("flag") or "--" + f.name.replace("_", "-")
        if meta.get("repeat"):
            parser.add_argument(flag, dest=f.name, action="append", default=[], help=meta["doc"])
        elif isinstance(f.default, bool):
            parser.add_argument(flag, dest=f.name, action="store_true", default=f.default, help=meta["doc"])
        else:
            kind = type(f.default) if f.default is not None else str
            parser.add_argument(
                flag, dest=f.name, type=kind, default=f.default, choices=meta.get("choices"),
                help=f"{meta['doc']} (default: {f.default})",
            )
    return cls(**vars(parser.parse_args(argv)))
