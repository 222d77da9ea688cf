"""A null-modem cable in software: two pseudo-terminals whose traffic is crossed over, at a baud rate.

What one side writes to its end (``end_a``, e.g. ``/dev/pts/4``) the other reads from its end (``end_b``) and
vice versa, as over a UART cable between a flight controller's TELEM2 and a companion computer. With a baud
rate each direction is paced to ``baud / 10`` bytes per second (8N1) and a bounded amount is held in flight:
when a reader falls behind, the writer's line fills and its writes stop, as on a real serial port. Pure
Python (pty + select), so it needs neither socat nor root.

    python -m hil.pty_bridge --baud 921600      # prints the two device paths, runs until Ctrl-C
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import signal
import sys
import termios
import threading
import time
import tty
from types import FrameType

# Bytes held in the bridge per direction before it stops reading the writer (about a UART driver's buffer).
_MAX_IN_FLIGHT_BYTES = 4096
_READ_CHUNK_BYTES = 4096
# Token-bucket depth: a burst of up to this much line time goes through at once (scheduling granularity).
_BURST_S = 0.005


class _Direction:
    """One way of the cable: bytes read from ``src`` (a pty master) are written to ``dst`` (the other)."""

    def __init__(self, src: int, dst: int, bytes_per_s: float | None) -> None:
        self.src = src
        self.dst = dst
        self.bytes_per_s = bytes_per_s
        self.pending = bytearray()
        self.carried = 0
        self._tokens = 0.0
        self._last_s = time.monotonic()

    def refill(self, now_s: float) -> None:
        """Adds the line time elapsed since the last call to the token bucket."""
        if self.bytes_per_s is not None:
            burst = max(64.0, self.bytes_per_s * _BURST_S)
            self._tokens = min(burst, self._tokens + (now_s - self._last_s) * self.bytes_per_s)
        self._last_s = now_s

    def allowance(self) -> int:
        """Bytes the line may carry now (everything waiting, without a baud rate)."""
        if self.bytes_per_s is None:
            return len(self.pending)
        return min(len(self.pending), int(self._tokens))

    def spend(self, n: int) -> None:
        """Records ``n`` bytes carried."""
        if self.bytes_per_s is not None:
            self._tokens -= n
        self.carried += n

    def wait_s(self) -> float:
        """How long until the next waiting byte may go (0 when it may go now or nothing waits)."""
        if not self.pending or self.bytes_per_s is None or self._tokens >= 1.0:
            return 0.0
        return (1.0 - self._tokens) / self.bytes_per_s


def _open_raw_pty() -> tuple[int, int, str]:
    """Opens a pty pair in raw mode (no echo, no line editing, 8 bit); returns (master, slave, slave path)."""
    master, slave = os.openpty()
    # Raw at once: with the default line discipline the slave would echo what arrives back into the
    # master (a loop through the bridge) and mangle binary bytes before the user's program sets raw mode.
    tty.setraw(slave, termios.TCSANOW)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


class PtyBridge:
    """Two pty pairs with their masters crossed over on a daemon thread.

    The bridge keeps both slave ends open itself, so a program may open, close and reopen its end (a
    restarted onboard process) without the other side seeing a hang-up.

    Args:
        baud: line rate in bit/s to emulate (bytes per second = baud / 10); None for no pacing.

    Raises:
        ValueError: ``baud`` is not positive.
        OSError: no pseudo-terminal could be allocated.
    """

    def __init__(self, baud: int | None = 921600) -> None:
        if baud is not None and baud <= 0:
            raise ValueError(f"baud must be positive, got {baud}")
        self.baud = baud
        self._master_a, self._slave_a, self.end_a = _open_raw_pty()
        try:
            self._master_b, self._slave_b, self.end_b = _open_raw_pty()
        except OSError:
            os.close(self._master_a)
            os.close(self._slave_a)
            raise
        rate = None if baud is None else baud / 10.0
        self._a_to_b = _Direction(self._master_a, self._master_b, rate)
        self._b_to_a = _Direction(self._master_b, self._master_a, rate)
        self._stop_r, self._stop_w = os.pipe()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="pty-bridge", daemon=True)
        self._thread.start()

    @property
    def bytes_a_to_b(self) -> int:
        """Bytes carried from ``end_a`` to ``end_b`` so far."""
        return self._a_to_b.carried

    @property
    def bytes_b_to_a(self) -> int:
        """Bytes carried from ``end_b`` to ``end_a`` so far."""
        return self._b_to_a.carried

    def _run(self) -> None:
        dirs = (self._a_to_b, self._b_to_a)
        while True:
            now = time.monotonic()
            for d in dirs:
                d.refill(now)
            readers = [self._stop_r] + [d.src for d in dirs if len(d.pending) < _MAX_IN_FLIGHT_BYTES]
            writers = [d.dst for d in dirs if d.pending and d.wait_s() == 0.0]
            waits = [w for w in (d.wait_s() for d in dirs) if w > 0.0]
            try:
                readable, writable, _ = select.select(readers, writers, [], min(waits) if waits else None)
            except (OSError, ValueError):  # a descriptor closed under us: the bridge is being shut down
                return
            if self._stop_r in readable:
                return
            for d in dirs:
                if d.src in readable:
                    # EAGAIN, or EIO when nothing holds the slave open (not while we hold it): read later.
                    with contextlib.suppress(OSError):
                        d.pending += os.read(d.src, _READ_CHUNK_BYTES)
                if d.dst not in writable:
                    continue
                d.refill(time.monotonic())
                n = d.allowance()
                if n <= 0:
                    continue
                try:
                    written = os.write(d.dst, d.pending[:n])
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    return
                del d.pending[:written]
                d.spend(written)

    def close(self) -> None:
        """Stops the thread and closes every descriptor (idempotent)."""
        if self._closed:
            return
        self._closed = True
        os.write(self._stop_w, b"x")
        self._thread.join(timeout=2.0)
        for fd in (
            self._master_a,
            self._slave_a,
            self._master_b,
            self._slave_b,
            self._stop_r,
            self._stop_w,
        ):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PtyBridge:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    """Creates the bridge, prints both ends and runs until Ctrl-C or SIGTERM."""
    p = argparse.ArgumentParser(
        prog="python -m hil.pty_bridge", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("--baud", type=int, default=921600, help="line rate to emulate, bit/s (0: unpaced)")
    args = p.parse_args(argv)
    if args.baud < 0:
        p.error(f"--baud must be >= 0, got {args.baud}")
    stop = threading.Event()

    def _on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    with PtyBridge(args.baud or None) as bridge:
        print(f"{bridge.end_a} <-> {bridge.end_b} at {args.baud or 'unpaced'} baud", flush=True)
        while not stop.wait(0.5):
            pass
        print(f"carried {bridge.bytes_a_to_b} B a->b, {bridge.bytes_b_to_a} B b->a")
    return 0


if __name__ == "__main__":
    sys.exit(main())
