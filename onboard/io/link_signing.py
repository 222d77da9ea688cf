"""MAVLink 2 signing for the autopilot link: the key file, the signature check and the pinned UDP peer.

Rules (``shared/reference/px4_mavlink.md``, MAVLink signing): the 32-byte key comes from a file only its owner
can read; a frame is accepted when its SHA-256 signature is right and its timestamp is newer than the last one of
its stream (link id, system, component), or, for a new stream, at most a minute older than our clock. Only
RADIO_STATUS may arrive unsigned (radios cannot sign), as in PX4.
"""

from __future__ import annotations

import errno
import hashlib
import hmac
import os
import stat
import time
from typing import Any, Final

from pymavlink.dialects.v20 import common as mavlink2

from onboard.io.link_types import LinkStats

__all__ = ["PinnedUdpPeer", "SignatureCheck", "allow_unsigned", "load_signing_key", "signing_timestamp_now"]

# Unsigned messages accepted even with signing on (PX4 does the same: radios cannot sign).
_UNSIGNED_ALLOWED_IDS: Final = frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS})
# MAVLink 2 signing timestamps count 10 us ticks since 2015-01-01 00:00:00 UTC.
_SIGNING_EPOCH_UNIX_S: Final = 1420070400
# A new signed stream is accepted when its timestamp is at most one minute behind ours (MAVLink spec).
_NEW_STREAM_TOLERANCE_TICKS: Final = 6_000_000
_MAX_SIGNING_STREAMS: Final = 256


def signing_timestamp_now() -> int:
    """Our clock as a MAVLink 2 signing timestamp (10 us ticks since 2015-01-01 00:00:00 UTC)."""
    return int((time.time() - _SIGNING_EPOCH_UNIX_S) * 100_000)


def allow_unsigned(_mav: Any, msg_id: int) -> bool:
    """pymavlink's ``allow_unsigned_callback``: the messages accepted unsigned even with signing on."""
    return msg_id in _UNSIGNED_ALLOWED_IDS


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """Reads a 32-byte MAVLink 2 signing key from a file only its owner can read.

    The file holds either the 32 raw key bytes or 64 hexadecimal digits (surrounding whitespace allowed). No
    error message ever contains the key or the file contents.

    Args:
        path: Key file; must be a regular file with no group/other permissions (``chmod 600``).

    Returns:
        The 32-byte secret key.

    Raises:
        PermissionError: If group or others may access the file.
        ValueError: If the file is not a regular file or does not hold a 32-byte key.
        OSError: If it cannot be opened.
    """
    # O_NOFOLLOW + fstat: the checked file is the file read (no symlink or swap between check and read);
    # O_NONBLOCK: a FIFO put in the key's place cannot hang the start-up.
    fd = os.open(os.fspath(path), os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"signing key {path} is not a regular file")
        if st.st_mode & 0o077:
            raise PermissionError(
                f"signing key {path} is accessible by group/others (mode {stat.S_IMODE(st.st_mode):o}); "
                "chmod 600 it"
            )
        with os.fdopen(fd, "rb", closefd=False) as handle:
            data = handle.read(1024)
    finally:
        os.close(fd)
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f"signing key {path} must hold 32 raw bytes or 64 hex digits")


class SignatureCheck:
    """MAVLink 2 signature check that, unlike pymavlink's, lets only a valid signature move a stream on.

    pymavlink's own check records a frame's timestamp before it checks the signature, so one forged frame with
    a far-future timestamp would make every later genuine frame of that stream "old". Installed as the parser's
    ``check_signature``.
    """

    def __init__(self, key: bytes, mav: Any, stats: LinkStats) -> None:
        """Holds the key and the streams' last timestamps.

        Args:
            key: The 32-byte signing key.
            mav: The pymavlink ``MAVLink`` object whose ``signing`` state our outgoing timestamps live in.
            stats: Counters; rejected replays are counted in ``stats.replayed``.
        """
        self._key = key
        self._mav = mav
        self._stats = stats
        self.stream_timestamps: dict[tuple[int, int, int], int] = {}

    def __call__(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """Checks one frame.

        Returns:
            True when the signature is right and the timestamp is newer than the stream's last one (or, for
            a new stream, at most a minute older than our clock).
        """
        signing = self._mav.signing
        expected = hashlib.sha256(self._key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return False
        timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        stream = (int(msgbuf[-13]), src_system, src_component)
        last = self.stream_timestamps.get(stream)
        now = max(int(signing.timestamp), signing_timestamp_now())
        if (last is not None and timestamp <= last) or (
            last is None and timestamp + _NEW_STREAM_TOLERANCE_TICKS < now
        ):
            self._stats.replayed += 1
            return False
        if last is None and len(self.stream_timestamps) >= _MAX_SIGNING_STREAMS:
            self.stream_timestamps.pop(next(iter(self.stream_timestamps)))
        self.stream_timestamps[stream] = timestamp
        # Our next outgoing timestamp must not fall behind an accepted one (MAVLink signing rule).
        signing.timestamp = max(int(signing.timestamp), timestamp)
        return True


class PinnedUdpPeer:
    """Makes a signed ``udpin`` connection answer only the address the autopilot's signed frames come from.

    pymavlink's UDP server sends every message to every address it ever received a datagram from, so a third
    process that sends one junk datagram to our port would get our whole stream (setpoints included) from
    then on. Here the receive path records each datagram's source, and the send set is the single source of
    the latest correctly signed autopilot frame whose origin is unambiguous.
    """

    def __init__(self, conn: Any) -> None:
        self._conn = conn
        self._port: Any = conn.port
        self._source: tuple[str, int] | None = None
        conn.clients = set()
        conn.clients_last_alive = {}
        conn.recv = self._recv

    def _recv(self, n: int | None = None) -> bytes | str:
        try:
            data, source = self._port.recvfrom(65535)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return ""
            raise
        # The link parses each datagram on its own (AutopilotLink._receive), so its messages are all its sender's.
        self._source = source
        return bytes(data)

    def authenticated(self) -> None:
        """The message just parsed is a valid signed autopilot frame: answer its source from now on."""
        if self._source is not None:
            self._conn.clients = {self._source}
            self._conn.clients_last_alive = {self._source: time.time()}
