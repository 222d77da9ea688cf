"""The console side of the long-running training commands: their output and argument types."""

from __future__ import annotations

import argparse
import io
import sys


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
