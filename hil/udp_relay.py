"""A loopback UDP relay that can cut, thin or delay a stream: the simplest fault injector.

Sits between a sender and a receiver (the simulator's LiDAR and the onboard runtime, say): it receives on
one port and forwards every datagram to another, unless told to drop them. Runs on a daemon thread and stops
by itself when closed.
"""

from __future__ import annotations

import random
import socket
import threading
import time


class UdpRelay:
    """Forwards datagrams from ``listen_port`` to ``forward_port`` on 127.0.0.1.

    Args:
        listen_port: where the sender sends.
        forward_port: where the receiver listens.
        host: loopback address used on both sides.
        seed: seeds the random packet loss.
    """

    def __init__(self, listen_port: int, forward_port: int, host: str = "127.0.0.1", seed: int = 0) -> None:
        self._rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self._rx.bind((host, listen_port))
        self._rx.settimeout(0.05)
        self._tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._dest = (host, forward_port)
        self._rng = random.Random(seed)
        self.drop_all = False
        self.loss_fraction = 0.0
        self.forwarded = 0
        self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"udp-relay-{listen_port}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._rx.recv(65535)
            except (TimeoutError, OSError):
                continue
            if self.drop_all or (self.loss_fraction > 0 and self._rng.random() < self.loss_fraction):
                self.dropped += 1
                continue
            try:
                self._tx.sendto(data, self._dest)
                self.forwarded += 1
            except OSError:
                self.dropped += 1

    def wait_for_traffic(self, timeout_s: float) -> bool:
        """Returns True once at least one datagram was forwarded, False after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while self.forwarded == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.forwarded > 0

    def close(self) -> None:
        """Stops the thread and closes both sockets."""
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._rx.close()
        self._tx.close()
