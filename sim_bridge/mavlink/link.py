"""One UDP MAVLink link of the autopilot: socket, robust parser, packer, peer tracking and signing.

PX4 parses UDP as a byte stream; here each datagram is parsed on its own and any partial frame left at its
end is counted and dropped, so a truncated frame cannot swallow the start of the next, valid datagram.
"""

from __future__ import annotations

import hashlib
import hmac
import socket
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

# MAVLink 2 signing timestamps count 10 us ticks since 2015-01-01 00:00:00 UTC.
_SIGNING_EPOCH_UNIX_S = 1420070400
# A new signed stream is accepted when its timestamp is at most one minute behind ours (MAVLink spec).
_NEW_STREAM_TOLERANCE_TICKS = 6_000_000
_MAX_SIGNING_STREAMS = 256
_SIGNATURE_TRAILER_LEN = 13
_IFLAG_SIGNED = 0x01


def signing_timestamp_now() -> int:
    """Returns the wall-clock MAVLink signing timestamp (10 us ticks since 2015-01-01)."""
    return int((time.time() - _SIGNING_EPOCH_UNIX_S) * 100_000)


@dataclass(frozen=True, slots=True)
class Datagram:
    """A received UDP payload and where it came from."""

    data: bytes
    source: tuple[str, int]


def is_signed(msg: mavlink2.MAVLink_message) -> bool:
    """True when the frame carries a MAVLink 2 signature trailer."""
    buf = msg.get_msgbuf()
    return len(buf) > 2 and buf[0] == mavlink2.PROTOCOL_MARKER_V2 and bool(buf[2] & _IFLAG_SIGNED)


class MavlinkLink:
    """A bound, non-blocking UDP socket speaking MAVLink 2 as one PX4 ``mavlink`` instance.

    Args:
        name: "onboard" or "gcs" (for counters and messages).
        host: address to bind and to speak first to.
        bind_port: local port (0 = OS-assigned).
        remote_port: the port spoken to until a peer talks.
        sysid: own system id.
        compid: own component id.
        signing_key: 32-byte key, or None for an unsigned link.
        link_id: MAVLink 2 signing link id of this link's outgoing stream.
        stream_timestamps: the table of last accepted timestamps per (link id, system, component) to use;
            links that share a key must share it, or a frame captured on one is accepted once on the other.
    """

    def __init__(
        self,
        name: str,
        host: str,
        bind_port: int,
        remote_port: int,
        sysid: int,
        compid: int,
        signing_key: bytes | None = None,
        link_id: int = 0,
        stream_timestamps: dict[tuple[int, int, int], int] | None = None,
    ) -> None:
        self.name = name
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setblocking(False)
            self._sock.bind((host, bind_port))
        except OSError:
            self._sock.close()
            raise
        self.local_address: tuple[str, int] = self._sock.getsockname()
        self.default_remote: tuple[str, int] = (host, remote_port)
        self._init_protocol(sysid, compid, signing_key, link_id, stream_timestamps)

    def _init_protocol(
        self,
        sysid: int,
        compid: int,
        signing_key: bytes | None,
        link_id: int,
        stream_timestamps: dict[tuple[int, int, int], int] | None,
    ) -> None:
        # The MAVLink state of a link, whatever carries its bytes (UDP here, a serial line in serial_link.py).
        self.peer: tuple[str, int] | None = None
        self._rx = mavlink2.MAVLink(None)
        self._rx.robust_parsing = True
        self._tx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._key = signing_key
        if signing_key is not None:
            self._tx.signing.secret_key = signing_key
            self._tx.signing.sign_outgoing = True
            self._tx.signing.link_id = link_id & 0xFF
            self._tx.signing.timestamp = signing_timestamp_now()
        self._stream_timestamps: dict[tuple[int, int, int], int] = (
            {} if stream_timestamps is None else stream_timestamps
        )
        self.sent = 0
        self.send_errors = 0

    @property
    def signing_enabled(self) -> bool:
        """True when this link has a signing key (incoming commands must be signed; outgoing are)."""
        return self._key is not None

    @property
    def stream_timestamps(self) -> dict[tuple[int, int, int], int]:
        """The replay table (last accepted timestamp per link id, system and component); shareable."""
        return self._stream_timestamps

    def has_key(self, key: bytes) -> bool:
        """True when this link signs with ``key`` (compared in constant time)."""
        return self._key is not None and hmac.compare_digest(self._key, key)

    @property
    def destination(self) -> tuple[str, int]:
        """Where replies and streams go: the latest peer, else the default remote."""
        return self.peer if self.peer is not None else self.default_remote

    def close(self) -> None:
        """Closes the socket."""
        self._sock.close()

    def receive(self, max_datagrams: int) -> list[Datagram]:
        """Returns up to ``max_datagrams`` pending datagrams without blocking."""
        out: list[Datagram] = []
        for _ in range(max_datagrams):
            try:
                data, source = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                # An ICMP error from an earlier send surfaces here on some platforms; the socket stays usable.
                continue
            out.append(Datagram(data, (str(source[0]), int(source[1]))))
        return out

    def parse(self, data: bytes) -> tuple[list[mavlink2.MAVLink_message], int]:
        """Parses one datagram.

        Returns:
            The decoded messages (MAVLink_bad_data included) and the number of malformed pieces not returned
            as messages (a truncated trailing frame, or a parser exception).
        """
        extra_bad = 0
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises more than MAVError on hostile input; never let it escape
            msgs = []
            extra_bad += 1
        if self._rx.buf_len() > 0:
            extra_bad += 1
        # Start the next datagram with a clean parser.
        self._rx.buf = bytearray()
        self._rx.buf_index = 0
        self._rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self._rx.have_prefix_error = False
        return msgs, extra_bad

    def verify_signature(self, msg: mavlink2.MAVLink_message) -> str:
        """Checks a signed frame against this link's key and the per-stream timestamps.

        The stream's timestamp advances only on a correct signature, so a forged frame cannot poison it.

        Returns:
            "" when valid, else "unsigned", "bad_signature", "replay" or "stale".
        """
        assert self._key is not None
        buf = bytes(msg.get_msgbuf())
        if not is_signed(msg) or len(buf) < mavlink2.HEADER_LEN_V2 + 2 + _SIGNATURE_TRAILER_LEN:
            return "unsigned"
        expected = hashlib.sha256(self._key + buf[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, buf[-6:]):
            return "bad_signature"
        link_id = buf[-_SIGNATURE_TRAILER_LEN]
        timestamp = int.from_bytes(buf[-12:-6], "little")
        stream = (link_id, msg.get_srcSystem(), msg.get_srcComponent())
        last = self._stream_timestamps.get(stream)
        if last is not None:
            if timestamp <= last:
                return "replay"
        elif timestamp + _NEW_STREAM_TOLERANCE_TICKS < max(
            self._tx.signing.timestamp, signing_timestamp_now()
        ):
            return "stale"
        if last is None and len(self._stream_timestamps) >= _MAX_SIGNING_STREAMS:
            self._stream_timestamps.pop(next(iter(self._stream_timestamps)))
        self._stream_timestamps[stream] = timestamp
        # Our next outgoing timestamp must not fall behind an accepted one (MAVLink signing rule).
        self._tx.signing.timestamp = max(self._tx.signing.timestamp, timestamp)
        return ""

    def refresh_signing_clock(self) -> None:
        """Keeps the outgoing signing timestamp at least at wall-clock time."""
        if self._key is not None:
            self._tx.signing.timestamp = max(self._tx.signing.timestamp, signing_timestamp_now())

    def send(self, msg: mavlink2.MAVLink_message, destination: tuple[str, int] | None = None) -> bool:
        """Packs (and signs, with a key) ``msg`` with this link's ids and sequence and sends it."""
        buf = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) % 256
        return self.send_raw(buf, destination)

    def send_raw(self, buf: bytes | bytearray, destination: tuple[str, int] | None = None) -> bool:
        """Sends bytes as they are (forwarding keeps the original header and signature)."""
        try:
            self._sock.sendto(bytes(buf), destination or self.destination)
        except OSError:
            self.send_errors += 1
            return False
        self.sent += 1
        return True
