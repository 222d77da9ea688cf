"""The simulated sensor's UDP output: payloads sent as a real OS1 sends them, fire and forget."""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterable

__all__ = ["LidarUdpSender"]


class LidarUdpSender:
    """Sends lidar payloads over UDP, as the sensor does: fire and forget, never blocking the simulator."""

    def __init__(self, host: str = "127.0.0.1", port: int = 7502) -> None:
        """Opens a non-blocking UDP socket aimed at ``(host, port)``.

        Args:
            host: Destination address (the onboard computer).
            port: Destination port (Ouster default 7502).
        """
        self.address = (host, port)
        self.sent = 0
        self.errors = 0
        self.last_error: str | None = None
        self._sock: socket.socket | None = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        # 320 packets/s of 12.6 kB: a larger send buffer rides out short scheduling hiccups of the sender.
        with contextlib.suppress(OSError):
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 21)

    def send(self, payload: bytes) -> bool:
        """Sends one payload; returns False (and counts it) instead of raising when the send fails."""
        if self._sock is None:
            self.errors += 1
            self.last_error = "sender closed"
            return False
        try:
            self._sock.sendto(payload, self.address)
        except OSError as exc:  # full buffer, unreachable host, ICMP refusals reported late...
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return False
        self.sent += 1
        return True

    def send_all(self, payloads: Iterable[bytes]) -> int:
        """Sends payloads in order; returns how many went out."""
        return sum(1 for p in payloads if self.send(p))

    def close(self) -> None:
        """Closes the socket (idempotent)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> LidarUdpSender:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
