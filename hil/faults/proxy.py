"""Loopback UDP fault proxies: the wire between the SITL and the onboard runtime, with faults on demand.

``UdpFaultProxy`` forwards datagrams in both directions between two endpoints: what arrives on its
``near`` socket (bound where the sender sends) goes out of its ``far`` socket to the receiver, and whatever
the receiver answers to the ``far`` socket goes back out of ``near`` to the last address the sender used.
That is what a MAVLink UDP link needs (PX4 and pymavlink's ``udpin`` both reply to the source address) and it
is harmless for the one-way LiDAR stream. Each direction has its own ``FaultSpec``: drop everything, thin
with a seeded RNG, add latency, swap neighbouring packets, duplicate, mutate (a callable that replaces a
datagram with zero or more datagrams) or stall (hold everything, then release the backlog in one burst).

One thread per proxy services both sockets with ``select`` and a time-ordered queue of delayed datagrams, so
latency keeps packet order and costs no thread per packet. ``close()`` stops it.
"""

from __future__ import annotations

import heapq
import random
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

Mutator = Callable[[bytes], list[bytes]]


@dataclass
class FaultSpec:
    """What one direction of a proxy does to its datagrams (all off by default: a clean wire).

    Attributes:
        drop_all: drop every datagram (a cut link).
        loss_fraction: drop each datagram with this probability (seeded RNG).
        delay_s: added one-way latency (order is kept).
        swap_pairs: hold every other datagram and send it after the next one (reordering).
        duplicate: send every datagram twice.
        mutate: replaces a datagram with the returned list (empty drops it; longer lists inject).
        stall: hold everything while set; clearing it releases the backlog at once.
    """

    drop_all: bool = False
    loss_fraction: float = 0.0
    delay_s: float = 0.0
    swap_pairs: bool = False
    duplicate: bool = False
    mutate: Mutator | None = None
    stall: bool = False


@dataclass
class DirectionStats:
    """Counters of one proxy direction."""

    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    duplicated: int = 0
    mutated: int = 0
    reordered: int = 0
    stalled: int = 0
    send_errors: int = 0


@dataclass
class _Direction:
    name: str
    spec: FaultSpec = field(default_factory=FaultSpec)
    stats: DirectionStats = field(default_factory=DirectionStats)
    held: bytes | None = None  # the first of a pair being swapped
    stalled: list[bytes] = field(default_factory=list)


class UdpFaultProxy:
    """A bidirectional loopback UDP proxy with per-direction faults.

    Args:
        near_port: port the proxy binds for the sender (the SITL sends here).
        far_port: the receiver's port (the onboard runtime listens there).
        host: loopback address of both sides.
        seed: seeds the random packet loss of both directions.
        name: for thread names and reports.
    """

    def __init__(
        self, near_port: int, far_port: int, host: str = "127.0.0.1", seed: int = 0, name: str = "udp"
    ) -> None:
        self.name = name
        self._host = host
        self._near = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._far = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for s in (self._near, self._far):
            # LiDAR bursts are 32 x 12.6 kB per frame; a stalled backlog is seconds of them.
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 23)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 23)
            s.setblocking(False)
        try:
            self._near.bind((host, near_port))
            self._far.bind((host, 0))
        except OSError:
            self.close_sockets()
            raise
        self._far_dest = (host, far_port)
        self._near_peer: tuple[str, int] | None = None  # the sender's address, learnt from its traffic
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self.forward = _Direction(f"{name}:forward")  # sender -> receiver
        self.backward = _Direction(f"{name}:backward")  # receiver -> sender
        self._queue: list[tuple[float, int, bool, bytes]] = []  # (due, seq, to_far, data)
        self._seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"fault-proxy-{name}", daemon=True)
        self._thread.start()

    # --- control ----------------------------------------------------------------------------------------

    def set_fault(self, forward: FaultSpec | None = None, backward: FaultSpec | None = None) -> None:
        """Replaces the fault of one or both directions (None leaves a direction as it is)."""
        with self._lock:
            for d, spec in ((self.forward, forward), (self.backward, backward)):
                if spec is None:
                    continue
                if d.spec.stall and not spec.stall:
                    self._release_stalled(d)
                d.spec = spec

    def clear(self) -> None:
        """Both directions back to a clean wire (a stall releases its backlog, a held packet is sent)."""
        with self._lock:
            for d in (self.forward, self.backward):
                if d.spec.stall:
                    self._release_stalled(d)
                if d.held is not None:
                    self._enqueue(d is self.forward, d.held, 0.0)
                    d.held = None
                d.spec = FaultSpec()

    def wait_for_traffic(self, timeout_s: float, both: bool = False) -> bool:
        """Waits (bounded) until a datagram went forward (and backward with ``both``); returns success."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.forward.stats.forwarded > 0 and (not both or self.backward.stats.forwarded > 0):
                return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        """Stops the thread and closes both sockets (idempotent)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.close_sockets()

    def close_sockets(self) -> None:
        """Closes the sockets (used by ``close`` and on a failed bind)."""
        for s in (self._near, self._far):
            s.close()

    # --- the loop ---------------------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            timeout = 0.02
            with self._lock:
                if self._queue:
                    timeout = min(timeout, max(0.0, self._queue[0][0] - time.monotonic()))
            try:
                readable, _, _ = select.select([self._near, self._far], [], [], timeout)
            except (OSError, ValueError):  # closed under us
                return
            for sock in readable:
                self._drain(sock)
            self._send_due()

    def _drain(self, sock: socket.socket) -> None:
        for _ in range(4096):
            try:
                data, source = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable from an earlier send: the socket stays usable
                continue
            with self._lock:
                if sock is self._near:
                    self._near_peer = (str(source[0]), int(source[1]))
                    self._apply(self.forward, data, to_far=True)
                else:
                    self._apply(self.backward, data, to_far=False)

    def _apply(self, d: _Direction, data: bytes, to_far: bool) -> None:
        spec = d.spec
        d.stats.received += 1
        if spec.drop_all or (spec.loss_fraction > 0.0 and self._rng.random() < spec.loss_fraction):
            d.stats.dropped += 1
            return
        out = [data]
        if spec.mutate is not None:
            try:
                out = spec.mutate(data)
            except Exception:  # a broken mutator must not kill the wire; the datagram passes unchanged
                out = [data]
            if out != [data]:
                d.stats.mutated += 1
            if not out:
                d.stats.dropped += 1
                return
        if spec.duplicate:
            out = [p for p in out for _ in range(2)]
            d.stats.duplicated += 1
        if spec.stall:
            d.stalled.extend(out)
            d.stats.stalled += len(out)
            return
        for packet in out:
            if spec.swap_pairs:
                if d.held is None:
                    d.held = packet
                    continue
                self._enqueue(to_far, packet, spec.delay_s)
                packet, d.held = d.held, None
                d.stats.reordered += 1
            self._enqueue(to_far, packet, spec.delay_s)

    def _release_stalled(self, d: _Direction) -> None:
        for packet in d.stalled:
            self._enqueue(d is self.forward, packet, 0.0)
        d.stalled.clear()

    def _enqueue(self, to_far: bool, data: bytes, delay_s: float) -> None:
        self._seq += 1
        heapq.heappush(self._queue, (time.monotonic() + delay_s, self._seq, to_far, data))

    def _send_due(self) -> None:
        now = time.monotonic()
        while True:
            with self._lock:
                if not self._queue or self._queue[0][0] > now:
                    return
                _, _, to_far, data = heapq.heappop(self._queue)
                d = self.forward if to_far else self.backward
                dest = self._far_dest if to_far else self._near_peer
            if dest is None:
                d.stats.dropped += 1  # nobody has spoken on the near side yet: nowhere to answer
                continue
            try:
                (self._far if to_far else self._near).sendto(data, dest)
                d.stats.forwarded += 1
            except BlockingIOError:
                d.stats.send_errors += 1  # a full socket buffer drops, as a congested link would
            except OSError:
                d.stats.send_errors += 1
