"""The console side of the long-running training commands: their output and argument types."""

from __future__ import annotations

import argparse
import dataclasses
import io
import sys
from collections.abc import Callable, Sequence
from typing import Any

from configflags import attribute_docs


def line_buffered_stdout() -> None:
    """Flush standard output at every line, also where it goes to a file.

    The training commands run for hours under ``nohup ... > run.log``, and Python buffers a redirected stdout
    in blocks: without this the per-epoch and per-iteration lines reach the log only when the job ends, and a
    job killed part-way leaves a log that stops long before it did.
    """
    for stream in (sys.stdout, sys.stderr):
        if isinstance(stream, io.TextIOWrapper) and not stream.line_buffering:
            stream.reconfigure(line_buffering=True)


def positive_int(text: str) -> int:
    """An argparse type: a whole number above zero (``--workers``), refused with the value otherwise."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a number above zero, got {value}")
    return value


class _StoreTuple(argparse.Action):
    """Stores the flag's values as a tuple (what the config's ``tuple[T, ...]`` field holds)."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, tuple(values or ()))


class _AppendTuple(argparse.Action):
    """Appends the flag's value to a tuple, one per repetition of the flag."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, (*getattr(namespace, self.dest, ()), values))


def add_list_flag(
    parser: argparse.ArgumentParser,
    cls: type,
    field_name: str,
    *names: str,
    item: Callable[[str], Any] = str,
    choices: Sequence[Any] | None = None,
    metavar: str | None = None,
    repeat: bool = False,
    defaults: object | None = None,
    namespace: str = "config",
) -> None:
    """A ``tuple[T, ...]`` setting of the dataclass ``cls`` as space-separated values (``--sets train test``),
    or one value per repetition of the flag with ``repeat`` (``--continue-from A --continue-from B``).

    ``configflags`` reads a list from one comma-separated value; the commands whose documented spelling is
    space-separated or repeated add those fields here instead (``flag(skip=True)`` on the field), still with the
    field's description and default as the help, and into the namespace ``configflags.config_from_args`` reads.
    """
    text = attribute_docs(cls)[field_name]
    default = getattr(defaults, field_name) if defaults is not None else _field_default(cls, field_name)
    shown = " ".join(str(v) for v in default) if default else "empty"
    parser.add_argument(
        *names,
        dest=f"{namespace}.{field_name}",
        default=argparse.SUPPRESS,
        type=item,
        choices=choices,
        metavar=metavar,
        nargs=None if repeat else "+",
        action=_AppendTuple if repeat else _StoreTuple,
        help=f"{text} (default: {shown})".replace("%", "%%"),
    )


def _field_default(cls: type, name: str) -> Any:
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default
