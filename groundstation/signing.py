"""MAVLink 2 signing for the ground station: the key file, a replay check that cannot be poisoned, UDP pinning.

The ground station depends on pymavlink and onnxruntime only (DESIGN.md), so it cannot import the onboard
package's loader; this module holds the same rules (``onboard.io.autopilot_link.load_signing_key`` and
``sim_bridge.mavlink.config.load_signing_key`` are its twins, and ``tests/groundstation/test_signing.py`` runs
one set of cases against all three):

* The key file is a regular file only its owner can access (``chmod 600``, no symbolic link) holding 32 raw
  bytes or 64 hex digits. Neither the key nor the file's content ever appears in a message or a log.
* pymavlink's own signature check stores a frame's timestamp before it verifies the signature, so a single
  forged frame with a far-future timestamp would make every later genuine frame of that stream "old". The
  check here moves a stream's timestamp only on a valid signature, and accepts a new stream only when it is
  at most a minute behind the wall clock (MAVLink signing spec).
* pymavlink's ``udpin`` server sends to every address it ever heard from; with signing, the station answers
  only the source of the vehicle's latest correctly signed frame.
"""

from __future__ import annotations

import errno
import hashlib
import hmac
import os
import stat
import time
from typing import Any, Final

KEY_LEN: Final = 32
# MAVLink 2 signing timestamps count 10 us ticks since 2015-01-01 00:00:00 UTC.
_SIGNING_EPOCH_UNIX_S: Final = 1420070400
# A new signed stream is accepted when its timestamp is at most one minute behind ours (MAVLink spec).
_NEW_STREAM_TOLERANCE_TICKS: Final = 6_000_000
_MAX_STREAMS: Final = 256


def signing_timestamp_now() -> int:
    """The wall-clock MAVLink signing timestamp (10 us ticks since 2015-01-01)."""
    return int((time.time() - _SIGNING_EPOCH_UNIX_S) * 100_000)


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """Reads a 32-byte MAVLink 2 signing key from a file only its owner can access.

    Args:
        path: key file: 32 raw bytes or 64 hex digits (surrounding whitespace allowed), mode 600.

    Returns:
        The key.

    Raises:
        PermissionError: group or others may access the file.
        ValueError: not a regular file, or no 32-byte key in it.
        OSError: it cannot be opened (missing, or a symbolic link).
    """
    # O_NOFOLLOW + fstat: the checked file is the file read; O_NONBLOCK: a FIFO cannot hang the start-up.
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
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f"signing key {path} must hold {KEY_LEN} raw bytes or {2 * KEY_LEN} hex digits")


class SignatureChecker:
    """Replaces pymavlink's ``MAVLink.check_signature`` on one connection.

    Attributes:
        replayed: correctly signed frames refused for their timestamp (a captured frame sent again, or a new
            stream over a minute old).
    """

    def __init__(self, mav: Any, key: bytes) -> None:
        self._mav = mav
        self._key = key
        self._streams: dict[tuple[int, int, int], int] = {}
        self.replayed = 0

    def __call__(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """True when the signature is valid and the timestamp new enough; only then is the stream moved on."""
        expected = hashlib.sha256(self._key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return False
        timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        stream = (int(msgbuf[-13]), src_system, src_component)
        last = self._streams.get(stream)
        signing = self._mav.signing
        now = max(int(signing.timestamp), signing_timestamp_now())
        if (last is not None and timestamp <= last) or (
            last is None and timestamp + _NEW_STREAM_TOLERANCE_TICKS < now
        ):
            self.replayed += 1
            return False
        if last is None and len(self._streams) >= _MAX_STREAMS:
            self._streams.pop(next(iter(self._streams)))
        self._streams[stream] = timestamp
        # Our outgoing timestamp must not fall behind an accepted one (MAVLink signing rule).
        signing.timestamp = max(int(signing.timestamp), timestamp)
        return True


def refresh_signing_clock(mav: Any) -> None:
    """Keeps the outgoing signing timestamp at least at wall-clock time.

    pymavlink adds only 1 per frame sent, so a station that waited long for its vehicle would otherwise sign
    with timestamps over a minute old, which the autopilot refuses for a new stream.
    """
    mav.signing.timestamp = max(int(mav.signing.timestamp), signing_timestamp_now())


class PinnedUdpPeer:
    """Makes a ``udpin`` connection answer only the source of the last authenticated frame.

    The receive path records each datagram's source; :meth:`authenticated` (called for a correctly signed
    frame of the vehicle) makes that source the only destination, unless the parser still held bytes of an
    earlier datagram from elsewhere (then the frame's origin is ambiguous and nothing changes).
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
        # The monitor parses each datagram on its own (Monitor._read): its messages are all its sender's.
        self._source = source
        return bytes(data)

    @property
    def peer(self) -> tuple[str, int] | None:
        """Where the station sends (None until the vehicle's first authenticated frame)."""
        clients = self._conn.clients
        return next(iter(clients)) if len(clients) == 1 else None

    def authenticated(self) -> None:
        """The message just parsed is a valid signed frame of the vehicle: answer its source from now on."""
        if self._source is not None:
            self._conn.clients = {self._source}
            self._conn.clients_last_alive = {self._source: time.time()}
