"""Console output of the long-running training commands."""

from __future__ import annotations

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
