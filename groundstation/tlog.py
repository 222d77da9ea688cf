"""The .tlog format MAVProxy and QGroundControl write: per message, an 8-byte big-endian timestamp (µs since the
Unix epoch) followed by the raw MAVLink frame as it went over the wire (signature included).

pymavlink's ``mavutil.mavlink_connection("flight.tlog")`` replays it (and sets each message's ``_timestamp``
from the prefix); MAVExplorer and QGroundControl's log replay read it too.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Appends MAVLink frames to a .tlog file.

    Args:
        path: the file (parents created; an existing file is replaced, as MAVProxy does for a new log).
        wall_clock: source of the timestamps (wall-clock seconds: the format stores epoch µs).
        flush_every: frames between flushes, so a crash loses at most this many.
    """

    def __init__(
        self, path: str | os.PathLike[str], wall_clock: Callable[[], float] = time.time, flush_every: int = 50
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 -- held open for the whole flight
        self._wall_clock = wall_clock
        self._flush_every = max(1, flush_every)
        self.frames = 0
        self.bytes = 0

    def write(self, frame: bytes | bytearray, wall_time_s: float | None = None) -> None:
        """Records one raw MAVLink frame.

        Args:
            frame: the frame exactly as sent or received (``msg.get_msgbuf()``).
            wall_time_s: its time, epoch seconds; ``wall_clock()`` when None.
        """
        if self._file.closed or not frame:
            return
        t = self._wall_clock() if wall_time_s is None else wall_time_s
        self._file.write(_STAMP.pack(max(0, round(t * 1e6))))
        self._file.write(bytes(frame))
        self.frames += 1
        self.bytes += _STAMP.size + len(frame)
        if self.frames % self._flush_every == 0:
            self._file.flush()

    def write_message(self, msg: Any, wall_time_s: float | None = None) -> None:
        """Records a parsed or sent pymavlink message by its wire bytes."""
        self.write(msg.get_msgbuf(), wall_time_s)

    def close(self) -> None:
        """Flushes and closes the file (idempotent)."""
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_tlog(path: str | os.PathLike[str]) -> Iterator[tuple[float, Any]]:
    """Replays a .tlog with pymavlink, yielding (epoch seconds, message) for every decodable message.

    Args:
        path: the .tlog file.

    Yields:
        The timestamp from the file and the parsed message; BAD_DATA frames are skipped.
    """
    conn: Any = mavutil.mavlink_connection(str(path), dialect="common", robust_parsing=True)
    try:
        while True:
            msg = conn.recv_msg()
            if msg is None:
                return
            if msg.get_type() == "BAD_DATA":
                continue
            yield float(getattr(msg, "_timestamp", 0.0)), msg
    finally:
        conn.close()
