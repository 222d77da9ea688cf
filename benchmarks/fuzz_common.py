"""What every fuzz harness shares: the property's exceptions, the per-input time limit, the harness protocol,
the :class:`Target` record and the byte-level helpers (``benchmarks.fuzz_targets`` gathers the targets).
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import signal
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from types import FrameType
from typing import Any, Protocol

# The ground station sets this before importing mavutil; do the same so import order does not matter.
os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as M


class FuzzFailure(AssertionError):
    """The property is broken: an accepted input left bad state, or a valid input was not processed."""


class FuzzHang(Exception):
    """One input ran past the per-input time limit."""


@contextlib.contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    """Raises :class:`FuzzHang` inside the block after ``seconds`` (SIGALRM; main thread only, POSIX).

    A hang in native code that never returns to the interpreter is not caught here; the long run's parent
    process watches for that.
    """
    if seconds <= 0 or not hasattr(signal, "setitimer"):
        yield
        return

    def _alarm(_signum: int, _frame: FrameType | None) -> None:
        raise FuzzHang(f"input ran longer than {seconds} s")

    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)


class Harness(Protocol):
    """One parser under test, with its state."""

    def feed(self, data: bytes) -> None:
        """Feeds one input; raises FuzzFailure (or the parser's unexpected exception) on a violation."""

    def check(self) -> None:
        """Feeds a valid probe and raises FuzzFailure unless it is processed correctly."""

    def close(self) -> None:
        """Releases sockets and files."""


@dataclass
class Target:
    """A parser to fuzz.

    Attributes:
        name: short name (the JSON summary's key).
        parser: what is fuzzed, for the report.
        make: builds a fresh harness.
        generate: draws one input (structured and mutated inputs, not only random bytes).
        check_every: inputs between recovery probes in the long run (probes are slow for some targets).
    """

    name: str
    parser: str
    make: Callable[[], Harness]
    generate: Callable[[random.Random], bytes]
    check_every: int = 1


def _finite(*values: float) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise FuzzFailure(message)


def _parse_frames(chunks: Sequence[bytes]) -> list[Any]:
    """Decodes captured outgoing datagrams (what a peer would receive)."""
    mav = M.MAVLink(None)
    mav.robust_parsing = True
    out: list[Any] = []
    for chunk in chunks:
        out.extend(mav.parse_buffer(chunk) or [])
    return [m for m in out if m.get_type() != "BAD_DATA"]


def _byte_mutate(rng: random.Random, data: bytes) -> bytes:
    """Generic byte-level mutations of a seed (flip, overwrite, insert, delete, duplicate a slice)."""
    buf = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(6)
        if op == 0 and buf:
            i = rng.randrange(len(buf))
            buf[i] ^= 1 << rng.randrange(8)
        elif op == 1 and buf:
            buf[rng.randrange(len(buf))] = rng.randrange(256)
        elif op == 2:
            i = rng.randrange(len(buf) + 1)
            buf[i:i] = rng.randbytes(rng.randint(1, 8))
        elif op == 3 and buf:
            i = rng.randrange(len(buf))
            del buf[i : i + rng.randint(1, 16)]
        elif op == 4 and buf:
            i = rng.randrange(len(buf))
            j = min(len(buf), i + rng.randint(1, 32))
            k = rng.randrange(len(buf) + 1)
            buf[k:k] = buf[i:j]
        else:
            del buf[rng.randrange(len(buf) + 1) :]
    return bytes(buf)
