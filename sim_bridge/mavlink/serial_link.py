"""The autopilot's onboard link over a serial line, as PX4 runs it on TELEM2 to a companion computer.

A serial line is a byte stream, not datagrams: the parser keeps a partial frame from one read to the next
(``MavlinkLink`` resets it per datagram). Writes never block the simulation loop: what the line does not take
at once waits in a small transmit buffer, and a message that does not fit in it is dropped whole and counted
(PX4's ``mavlink`` module drops a message when its TX buffer lacks room), so a frame is never cut in two.

Needs pyserial (the ``sim`` and ``serial`` extras); imported only when a serial link is asked for.
"""

from __future__ import annotations

import os

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.mavlink.link import Datagram, MavlinkLink

_READ_CHUNK_BYTES = 4096
# Reads per receive() call: bounds the time one service() spends on a flooded line.
_MAX_READS = 64


def parse_serial_device(spec: str, default_baud: int = 921600) -> tuple[str, int]:
    """Splits ``DEVICE[,BAUD]`` (pymavlink's serial syntax) into the device path and the baud rate.

    Args:
        spec: e.g. ``/dev/ttyUSB0,921600`` or ``/dev/pts/4``.
        default_baud: baud rate when ``spec`` names none.

    Returns:
        (device, baud).

    Raises:
        ValueError: the device is empty or the baud rate is not a positive integer.
    """
    device, sep, baud_text = spec.partition(",")
    device = device.strip()
    if not device:
        raise ValueError(f"serial link {spec!r}: no device path")
    baud = default_baud
    if sep:
        try:
            baud = int(baud_text)
        except ValueError:
            raise ValueError(f"serial link {spec!r}: baud rate {baud_text!r} is not an integer") from None
    if baud <= 0:
        raise ValueError(f"serial link {spec!r}: baud rate must be positive, got {baud}")
    return device, baud


class SerialMavlinkLink(MavlinkLink):
    """One MAVLink 2 link of the autopilot on a serial device (a UART, a USB adapter or a pty).

    Args:
        name: link name for counters and messages ("onboard").
        device: serial device path.
        baud: line rate, bit/s (8N1: baud / 10 bytes per second).
        sysid: own system id.
        compid: own component id.
        signing_key: 32-byte key, or None for an unsigned link.
        link_id: MAVLink 2 signing link id of this link's outgoing stream.
        tx_buffer_s: how much line time the transmit buffer holds before messages are dropped, s.

    Raises:
        OSError: the device cannot be opened (pyserial's SerialException is an OSError).
        ImportError: pyserial is not installed.
    """

    def __init__(
        self,
        name: str,
        device: str,
        baud: int,
        sysid: int,
        compid: int,
        signing_key: bytes | None = None,
        link_id: int = 0,
        tx_buffer_s: float = 0.05,
    ) -> None:
        # The UDP base class would open a socket; set up the same protocol state without one.
        import serial  # pyserial: only needed when a serial link is used

        self.name = name
        self.device = device
        self.baud = baud
        # pyserial opens the device and sets raw 8N1 at the baud rate; the I/O itself goes to the descriptor
        # with os.read/os.write, because pyserial's non-blocking write spins on EAGAIN while the line is full,
        # and the simulation loop must never wait on the line.
        self._port = serial.Serial(device, baud, timeout=0, dsrdtr=False, rtscts=False, xonxoff=False)
        self._fd = self._port.fileno()
        os.set_blocking(self._fd, False)
        # The "address" of the peer on a point-to-point line: constant, so replies always go down the line.
        self.local_address = (device, baud)
        self.default_remote = (device, baud)
        self._init_protocol(sysid, compid, signing_key, link_id, None)
        self.bytes_received = 0
        self.bytes_sent = 0
        self._tx_pending = bytearray()
        self._tx_capacity_bytes = max(512, int(baud / 10 * tx_buffer_s))

    def close(self) -> None:
        """Closes the device."""
        self._port.close()

    def receive(self, max_datagrams: int) -> list[Datagram]:
        """Returns what the line delivered since the last call, as one chunk (never blocks)."""
        self._flush()
        chunks: list[bytes] = []
        for _ in range(min(max_datagrams, _MAX_READS)):
            try:
                data = os.read(self._fd, _READ_CHUNK_BYTES)
            except BlockingIOError:
                break
            except OSError:
                # A device that went away (USB adapter unplugged, the far end of a pty closed): nothing to
                # read, the loop carries on.
                break
            if not data:
                break
            chunks.append(bytes(data))
        if not chunks:
            return []
        data = b"".join(chunks)
        self.bytes_received += len(data)
        return [Datagram(data, self.default_remote)]

    def parse(self, data: bytes) -> tuple[list[mavlink2.MAVLink_message], int]:
        """Parses the next piece of the byte stream; a frame cut by the read boundary completes next time.

        Returns:
            The decoded messages (MAVLink_bad_data included) and the number of parser exceptions.
        """
        try:
            return list(self._rx.parse_buffer(data) or []), 0
        except Exception:  # hostile bytes: resynchronise on the next frame, never let it escape
            self._rx.buf = bytearray()
            self._rx.buf_index = 0
            self._rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
            self._rx.have_prefix_error = False
            return [], 1

    def send_raw(self, buf: bytes | bytearray, destination: tuple[str, int] | None = None) -> bool:
        """Queues one whole frame for the line (``destination`` is meaningless on a point-to-point line).

        Returns:
            False (counted in ``send_errors``) when the transmit buffer has no room for the whole frame.
        """
        if len(self._tx_pending) + len(buf) > self._tx_capacity_bytes:
            self._flush()
            if len(self._tx_pending) + len(buf) > self._tx_capacity_bytes:
                self.send_errors += 1
                return False
        self._tx_pending += buf
        self.sent += 1
        self._flush()
        return True

    def _flush(self) -> None:
        if not self._tx_pending:
            return
        try:
            n = os.write(self._fd, self._tx_pending)
        except OSError:
            # The line is full (EAGAIN) or gone; what is queued waits, or send_raw drops what overflows.
            return
        self.bytes_sent += n
        del self._tx_pending[:n]
