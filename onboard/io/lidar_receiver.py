"""Ouster lidar UDP packets in, destaggered range frames out (complete, or with a few packets missing).

The sensor metadata JSON (what an OS1 serves at ``/api/v1/sensor/metadata``) is the only description of the
sensor used here: packet size, profile, columns per packet, frame size and destagger shifts all come from it
through ``ouster.sdk.core`` (``SensorInfo``, ``PacketFormat``, ``destagger``). Packets are decoded with the
SDK's own field accessors (``PacketFormat.packet_field`` / ``packet_header``).

Why not ``core.FrameBatcher``: it releases a frame only when the first packet of the *next* frame arrives (one
packet, ~3 ms, of extra latency), it cannot report duplicates, and a single late packet of the previous frame
splits the frame being filled (measured with ouster-sdk 1.0.1: the batcher starts a new frame on any frame-id
change). The assembler below keeps two frames open, so packets reordered across a frame boundary still land
in the right frame, and it emits a frame the moment its last missing packet arrives.

Lost packets. A frame that cannot be completed any more is delivered anyway when at least
``min_column_fraction`` (default 0.75) of the columns the sensor measures (its azimuth window) are present and
valid, as a real Ouster driver does: the missing columns are "no return" (range 0, which the TSDF treats as no
information; do not combine this with ``TsdfConfig.clear_no_return``, which would carve them as free space) and
their timestamps are the nominal column times of the frame. Such frames are counted in ``frames_partial`` and
their absent packets in ``packets_missing``; frames with fewer columns are dropped (``incomplete_frames``).
Without this, 10 % packet loss would leave 0.9^32 = 3 % of the 32-packet frames and ground the vehicle on a
stale LiDAR. A frame is given up for completion (delivered partial or dropped) when a newer frame has received
``reorder_packets`` packets (packets reordered across a boundary by fewer than that still land), when a frame
two ids newer opens, or ``frame_timeout_periods`` after its first packet.

Packet acceptance, in order (each rejection is counted in ``LidarReceiverStats`` and the packet dropped):

1. size must equal ``PacketFormat.lidar_packet_size`` (this is also the profile check: no two supported
   profiles share a size for the same beam count and columns per packet);
2. measurement ids must be the consecutive columns of one packet slot of the frame, and for profiles with a
   packet header the init id and serial number must be the metadata's (another sensor's packets);
3. the frame id must be consistent with the sensor clock: its frame start time (from the column timestamps)
   must be ``delta_frame_id`` frame periods after the newest frame's, within half a period, and the frame no
   older than the last few emitted. A packet with a corrupted frame id is rejected; a sensor restart (frame
   ids and clock both reset, whether or not consistently with each other) is followed after
   ``resync_packets`` mutually consistent packets (the frames still open are finished as they are).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
import ouster.sdk.core as core

from onboard.messages import LidarScan

__all__ = [
    "LidarFrameAssembler",
    "LidarMetadataError",
    "LidarReceiver",
    "LidarReceiverStats",
    "load_sensor_info",
]

_NS_PER_S: Final = 1_000_000_000
# 320 packets/s of 12.6 kB is 4 MB/s; 8 MiB holds two seconds, enough to ride out a stalled control loop.
_DEFAULT_RCVBUF_BYTES: Final = 8 << 20
_MAX_UDP_PAYLOAD: Final = 65536
# A datagram burst larger than this is left for the next poll, so one poll never starves the control tick.
_DEFAULT_MAX_DATAGRAMS_PER_POLL: Final = 4096
# Frames kept open: the newest and the one before it (packets reordered across a frame boundary).
_OPEN_FRAMES: Final = 2
# Ids of recently emitted frames remembered to tell a duplicate of an emitted packet from a late one.
_EMITTED_MEMORY: Final = 8


class LidarMetadataError(ValueError):
    """The sensor metadata file is missing, unreadable or not Ouster sensor metadata."""


def load_sensor_info(metadata_json_path: str | os.PathLike[str]) -> core.SensorInfo:
    """Reads and validates an Ouster sensor metadata JSON file.

    Args:
        metadata_json_path: Path to the metadata file.

    Returns:
        The parsed ``core.SensorInfo``.

    Raises:
        LidarMetadataError: If the file is missing, unreadable, not JSON, or not usable Ouster metadata.
    """
    path = Path(metadata_json_path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise LidarMetadataError(f"Ouster sensor metadata file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LidarMetadataError(f"cannot read Ouster sensor metadata file {path}: {exc}") from exc
    try:
        # The SDK's own parse errors are terse ("Invalid value at line 1"); name the problem ourselves first.
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LidarMetadataError(f"Ouster sensor metadata file {path} is not valid JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise LidarMetadataError(f"Ouster sensor metadata file {path} does not hold a JSON object")
    try:
        info = core.SensorInfo(text)
    except (RuntimeError, ValueError) as exc:
        raise LidarMetadataError(f"{path} is not valid Ouster sensor metadata: {exc}") from exc
    fmt = info.format
    if info.w <= 0 or info.h <= 0 or fmt.columns_per_packet <= 0 or info.w % fmt.columns_per_packet != 0:
        raise LidarMetadataError(
            f"{path}: unusable data format ({info.h} beams x {info.w} columns, "
            f"{fmt.columns_per_packet} columns per packet)"
        )
    if fmt.fps <= 0:
        raise LidarMetadataError(f"{path}: metadata gives no frame rate (lidar_mode missing?)")
    if len(fmt.pixel_shift_by_row) != info.h:
        raise LidarMetadataError(f"{path}: pixel_shift_by_row has {len(fmt.pixel_shift_by_row)} rows")
    return info


@dataclass
class LidarReceiverStats:
    """Counters of the lidar receiver. Every dropped packet is counted in exactly one of the drop counters.

    Attributes:
        received: Datagrams read (and packets handed to ``decode_packets``).
        wrong_size: Dropped: size differs from the metadata's lidar packet size (or another profile).
        malformed: Dropped: right size, but measurement ids are not one packet slot of the frame.
        wrong_sensor: Dropped: init id or serial number in the packet header differ from the metadata's.
        wrong_frame_id: Dropped: frame id inconsistent with the sensor clock, or older than any frame still
            remembered (corrupted, or a restart not yet confirmed).
        late_frames: Dropped: the packet's frame was already given up (its successor progressed, or it timed
            out) - a packet that arrived too late, including a missing packet of a frame emitted partial.
        duplicates: Dropped: a packet already placed in its open frame, or one of a frame already emitted.
        incomplete_frames: Frames given up without being emitted: fewer than ``min_column_fraction`` of
            their columns present (lost packets, invalid columns; the partial frame the stream is joined in
            counts too when it is short).
        frames_out: Frames emitted, complete or partial.
        frames_partial: Frames emitted with missing or invalid columns (as no return); included in
            ``frames_out``.
        packets_missing: Packets absent from the frames emitted partial (summed over those frames).
        resyncs: Times the assembler followed a frame id / clock discontinuity (sensor restart).
        socket_errors: ``recv`` failures other than "nothing to read".
    """

    received: int = 0
    wrong_size: int = 0
    malformed: int = 0
    wrong_sensor: int = 0
    wrong_frame_id: int = 0
    late_frames: int = 0
    duplicates: int = 0
    incomplete_frames: int = 0
    frames_out: int = 0
    frames_partial: int = 0
    packets_missing: int = 0
    resyncs: int = 0
    socket_errors: int = 0


@dataclass
class _OpenFrame:
    frame_id: int
    start_ns: float  # sensor-clock time of column 0, inferred from the first packet's timestamps
    opened_monotonic_s: float
    range_mm: npt.NDArray[np.uint32]  # (H, W) staggered, as on the wire
    timestamps_ns: npt.NDArray[np.int64]  # (W,)
    column_valid: npt.NDArray[np.bool_]  # (W,)
    slot_received: npt.NDArray[np.bool_]  # (packets per frame,)
    slots_missing: int


class LidarFrameAssembler:
    """Turns a stream of lidar packets into destaggered frames (no socket; see ``LidarReceiver``).

    Not thread-safe: one thread feeds it.
    """

    def __init__(
        self,
        info: core.SensorInfo,
        *,
        resync_packets: int = 4,
        frame_timeout_periods: float = 2.0,
        min_column_fraction: float = 0.75,
        reorder_packets: int = 4,
    ):
        """Prepares the packet format and the frame buffers of one sensor.

        Args:
            info: Sensor metadata.
            resync_packets: Consecutive, mutually consistent packets with an unexpected frame id/clock after
                which the assembler follows them (a sensor restart).
            frame_timeout_periods: An open frame is given up this many frame periods (local receive time)
                after its first packet, so a stream that stops does not keep a partial frame forever.
            min_column_fraction: A frame that can no longer be completed is still emitted (missing columns as
                no return) when at least this fraction of the columns in the azimuth window are present and
                valid; 1.0 emits complete frames only.
            reorder_packets: An incomplete frame is given up once a newer frame has this many packets; a
                packet reordered across the frame boundary by fewer still lands in its frame.
        """
        if resync_packets < 1:
            raise ValueError("resync_packets must be >= 1")
        if not (0.0 < min_column_fraction <= 1.0):
            raise ValueError(f"min_column_fraction must be in (0, 1], got {min_column_fraction}")
        if reorder_packets < 1:
            raise ValueError("reorder_packets must be >= 1")
        self.info = info
        self.packet_format = core.PacketFormat(info)
        self.stats = LidarReceiverStats()
        self._pf = self.packet_format
        self._rows = int(info.h)
        self._columns = int(info.w)
        self._cpp = int(info.format.columns_per_packet)
        self._slots = self._columns // self._cpp
        self._packet_size = int(self._pf.lidar_packet_size)
        self._has_header = int(self._pf.packet_header_size) > 0
        self._init_id = int(info.init_id)
        self._serial = int(info.sn)
        self._frame_id_modulo = int(self._pf.max_frame_id) + 1
        self._period_ns = _NS_PER_S / float(info.format.fps)
        self._column_period_ns = self._period_ns / self._columns
        self._timeout_s = frame_timeout_periods * self._period_ns / _NS_PER_S
        self._resync_packets = resync_packets
        self._required_columns = self._columns_in_window(info)
        # ceil, with a little slack so that 0.75 of 512 columns is 384 and not 385 after rounding error.
        self._min_columns = max(1, math.ceil(min_column_fraction * int(self._required_columns.sum()) - 1e-9))
        self._reorder_packets = reorder_packets
        self._column_index = np.arange(self._columns, dtype=np.float64)
        self._slot_mids = np.arange(self._cpp, dtype=np.int64)
        self._open: dict[int, _OpenFrame] = {}
        self._newest_id: int | None = None
        self._newest_start_ns = 0.0
        # (frame id, slots received) of recently emitted frames: a packet for a slot a partial frame lacked is
        # late, one for a slot it had is a duplicate.
        self._emitted: deque[tuple[int, npt.NDArray[np.bool_]]] = deque(maxlen=_EMITTED_MEMORY)
        # Candidate discontinuity: (frame id, frame start ns, count of consistent rejected packets).
        self._candidate: tuple[int, float, int] | None = None

    @classmethod
    def from_metadata(cls, metadata_json_path: str | os.PathLike[str]) -> LidarFrameAssembler:
        """Builds an assembler from a metadata file (offline replay).

        Args:
            metadata_json_path: Path to the Ouster metadata JSON.

        Returns:
            A fresh assembler.

        Raises:
            LidarMetadataError: As ``load_sensor_info``.
        """
        return cls(load_sensor_info(metadata_json_path))

    def _columns_in_window(self, info: core.SensorInfo) -> npt.NDArray[np.bool_]:
        # An azimuth window limits the columns the sensor measures; columns outside it are never valid.
        start, end = (int(c) for c in info.format.column_window)
        cols = np.arange(self._columns)
        if start <= end:
            return (cols >= start) & (cols <= end)
        return (cols >= start) | (cols <= end)

    # ------------------------------------------------------------------------------------------ public API

    def decode_packets(
        self, packets: Iterable[bytes | bytearray | memoryview], received_monotonic_s: float | None = None
    ) -> list[LidarScan]:
        """Feeds packets in arrival order and returns the frames they completed.

        Args:
            packets: Raw UDP payloads.
            received_monotonic_s: Receive time to stamp them with; ``time.monotonic()`` when omitted.

        Returns:
            Frames (complete or partial), oldest first.
        """
        now_s = time.monotonic() if received_monotonic_s is None else received_monotonic_s
        out: list[LidarScan] = []
        for payload in packets:
            data = np.frombuffer(payload, dtype=np.uint8)
            out.extend(self.add_packet_frames(data, now_s))
        return out

    def add_packet(self, data: npt.NDArray[np.uint8], received_monotonic_s: float) -> LidarScan | None:
        """Adds one packet; returns the newest frame it completed or gave up as partial, if any.

        One packet finalises at most one frame unless frames are lost whole while another is short of
        ``reorder_packets`` packets; ``add_packet_frames`` returns every frame in that case too.

        Args:
            data: The UDP payload as a uint8 array (it is not kept: the fields are copied out).
            received_monotonic_s: Local receive time.

        Returns:
            The frame, or None.
        """
        frames = self.add_packet_frames(data, received_monotonic_s)
        return frames[-1] if frames else None

    def add_packet_frames(self, data: npt.NDArray[np.uint8], received_monotonic_s: float) -> list[LidarScan]:
        """Adds one packet; returns the frames it finalised, oldest first. Never raises on bad contents.

        Args:
            data: The UDP payload as a uint8 array (it is not kept: the fields are copied out).
            received_monotonic_s: Local receive time.

        Returns:
            The frame the packet completed and/or older frames it made give up (emitted partial when enough
            of their columns are present); usually empty.
        """
        out: list[LidarScan] = []
        self.stats.received += 1
        if data.shape[0] != self._packet_size:
            self.stats.wrong_size += 1
            return out
        try:
            fields = self._parse(data)
        except (ValueError, RuntimeError):  # the SDK refused the buffer: treat as malformed, never raise
            self.stats.malformed += 1
            return out
        if fields is None:
            return out
        frame_id, slot, start_ns, timestamps_ns, status_valid, range_mm = fields
        frame = self._frame_for(frame_id, slot, start_ns, received_monotonic_s, out)
        if frame is None:
            return out
        if frame.slot_received[slot]:
            self.stats.duplicates += 1  # never overwrite: the first copy is already in place
            return out
        cols = slice(slot * self._cpp, (slot + 1) * self._cpp)
        # Columns the sensor marked invalid carry no measurement; keep them at "no return".
        range_mm[:, ~status_valid] = 0
        frame.range_mm[:, cols] = range_mm
        frame.timestamps_ns[cols] = timestamps_ns
        frame.column_valid[cols] = status_valid
        frame.slot_received[slot] = True
        frame.slots_missing -= 1
        if frame.slots_missing == 0:
            self._close(frame.frame_id, received_monotonic_s, out)
        elif self._slots - frame.slots_missing >= self._reorder_packets:
            # The stream has moved on into this frame: older frames will not get their missing packets.
            self._close_older_than(frame.frame_id, received_monotonic_s, out)
        return out

    def expire(self, now_monotonic_s: float) -> list[LidarScan]:
        """Gives up open frames older than the frame timeout (called by the receiver on every poll).

        Args:
            now_monotonic_s: Current local time.

        Returns:
            The timed-out frames that had enough columns to be emitted partial, oldest first.
        """
        out: list[LidarScan] = []
        timed_out = [
            fid
            for fid, frame in self._open.items()
            if now_monotonic_s - frame.opened_monotonic_s > self._timeout_s
        ]
        if timed_out:
            # Frames go out in frame-id order: everything older than the newest timed-out frame goes too.
            newest = max(timed_out, key=self._delta)
            self._close_older_than(newest, now_monotonic_s, out)
            self._close(newest, now_monotonic_s, out)
        return out

    def pixel_timestamps_ns(self, scan: LidarScan) -> npt.NDArray[np.int64]:
        """Returns the (H, W) measurement time of every destaggered pixel of ``scan``.

        Args:
            scan: A frame from this assembler.

        Returns:
            int64 ns of the sensor clock; pixel (r, j) is ``scan.timestamps_ns[(j - shift[r]) % W]``.
        """
        staggered = np.broadcast_to(scan.timestamps_ns, (self._rows, self._columns))
        return np.asarray(core.destagger(self.info, np.ascontiguousarray(staggered)), dtype=np.int64)

    # ------------------------------------------------------------------------------------------- internals

    def _parse(
        self, data: npt.NDArray[np.uint8]
    ) -> tuple[int, int, float, npt.NDArray[np.int64], npt.NDArray[np.bool_], npt.NDArray[np.uint32]] | None:
        pf = self._pf
        if self._has_header and (
            int(pf.init_id(data)) != self._init_id or int(pf.prod_sn(data)) != self._serial
        ):
            self.stats.wrong_sensor += 1
            return None
        mids = pf.packet_header(core.ColHeader.MEASUREMENT_ID, data).astype(np.int64)
        first = int(mids[0])
        if (
            first % self._cpp != 0
            or first + self._cpp > self._columns
            or not np.array_equal(mids - first, self._slot_mids)
        ):
            self.stats.malformed += 1
            return None
        timestamps_ns = pf.packet_header(core.ColHeader.TIMESTAMP, data).astype(np.int64)
        status_valid = (pf.packet_header(core.ColHeader.STATUS, data) & 1).astype(bool)
        if not status_valid.any():
            # Without one valid column there is no timestamp to check the frame id against.
            self.stats.malformed += 1
            return None
        k = int(np.argmax(status_valid))
        start_ns = float(timestamps_ns[k]) - (first + k) * self._column_period_ns
        range_mm = np.asarray(pf.packet_field(core.ChanField.RANGE, data), dtype=np.uint32)
        return int(pf.frame_id(data)), first // self._cpp, start_ns, timestamps_ns, status_valid, range_mm

    def _delta(self, frame_id: int) -> int:
        assert self._newest_id is not None
        m = self._frame_id_modulo
        return (frame_id - self._newest_id + m // 2) % m - m // 2

    def _frame_for(
        self, frame_id: int, slot: int, start_ns: float, now_s: float, out: list[LidarScan]
    ) -> _OpenFrame | None:
        """Finds or opens the frame a packet belongs to, or counts why it is dropped."""
        if self._newest_id is None:
            return self._open_frame(frame_id, start_ns, now_s, out)
        delta = self._delta(frame_id)
        clock_delta = (start_ns - self._newest_start_ns) / self._period_ns
        # A packet far older than any frame still tracked is no late packet but a restarted sensor whose frame
        # ids and clock both began again from zero (an OS1 counts both from power-up): consistent with each
        # other, it would otherwise be taken for a late packet of a long-gone frame forever.
        if abs(clock_delta - delta) > 0.5 or delta < -_EMITTED_MEMORY:
            if self._confirms_discontinuity(frame_id, start_ns, now_s, out):
                return self._open_frame(frame_id, start_ns, now_s, out)
            self.stats.wrong_frame_id += 1
            return None
        self._candidate = None
        if delta > 0:
            return self._open_frame(frame_id, start_ns, now_s, out)
        frame = self._open.get(frame_id)
        if frame is not None:
            return frame
        emitted = next((slots for fid, slots in self._emitted if fid == frame_id), None)
        if emitted is not None and emitted[slot]:
            self.stats.duplicates += 1
        else:
            self.stats.late_frames += 1
        return None

    def _confirms_discontinuity(
        self, frame_id: int, start_ns: float, now_s: float, out: list[LidarScan]
    ) -> bool:
        """Tracks runs of rejected packets that agree with each other; True (after a reset) once confirmed."""
        cand = self._candidate
        count = 1
        if cand is not None:
            m = self._frame_id_modulo
            d = (frame_id - cand[0] + m // 2) % m - m // 2
            if abs((start_ns - cand[1]) / self._period_ns - d) <= 0.5:
                count = cand[2] + 1
        if count < self._resync_packets:
            self._candidate = (frame_id, start_ns, count)
            return False
        # The earlier packets of the run were counted as wrong_frame_id; the stream continues from this one.
        self._candidate = None
        self.stats.resyncs += 1
        # The frames still open belong to the stream before the discontinuity: finished as they are (emitted
        # partial when enough of them arrived, before any frame of the new stream).
        for fid in sorted(self._open, key=self._delta):
            self._close(fid, now_s, out)
        self._emitted.clear()
        return True

    def _open_frame(self, frame_id: int, start_ns: float, now_s: float, out: list[LidarScan]) -> _OpenFrame:
        self._newest_id = frame_id
        self._newest_start_ns = start_ns
        # Keep only the frame just before the new one open; anything older can no longer be completed.
        for fid in sorted(self._open, key=self._delta):
            if self._delta(fid) < -(_OPEN_FRAMES - 1):
                self._close(fid, now_s, out)
        frame = _OpenFrame(
            frame_id=frame_id,
            start_ns=start_ns,
            opened_monotonic_s=now_s,
            range_mm=np.zeros((self._rows, self._columns), dtype=np.uint32),
            timestamps_ns=np.zeros(self._columns, dtype=np.int64),
            column_valid=np.zeros(self._columns, dtype=bool),
            slot_received=np.zeros(self._slots, dtype=bool),
            slots_missing=self._slots,
        )
        self._open[frame_id] = frame
        return frame

    def _close_older_than(self, frame_id: int, now_s: float, out: list[LidarScan]) -> None:
        """Finalises every open frame older than ``frame_id``, oldest first."""
        reference = self._delta(frame_id)
        for fid in sorted(self._open, key=self._delta):
            if self._delta(fid) < reference:
                self._close(fid, now_s, out)

    def _close(self, frame_id: int, now_s: float, out: list[LidarScan]) -> None:
        """Finalises an open frame: emitted (complete or partial) into ``out``, or dropped when too short."""
        frame = self._open.get(frame_id)
        if frame is None:
            return
        # Frames go out in frame-id order: an older frame still open can no longer be emitted after this one.
        self._close_older_than(frame_id, now_s, out)
        del self._open[frame_id]
        present = frame.column_valid & self._required_columns
        if int(present.sum()) < self._min_columns:
            self.stats.incomplete_frames += 1
            return
        if not np.array_equal(present, self._required_columns):
            self.stats.frames_partial += 1
            self.stats.packets_missing += frame.slots_missing
        missing = ~frame.column_valid
        if missing.any():
            # Columns without a measurement (lost, invalid, outside the azimuth window) get the nominal column
            # time of this frame, so it registers at its own timestamps; their ranges are 0: no information.
            nominal = np.rint(frame.start_ns + self._column_index * self._column_period_ns).astype(np.int64)
            frame.timestamps_ns[missing] = nominal[missing]
        self._emitted.append((frame.frame_id, frame.slot_received))
        destaggered_mm = core.destagger(self.info, frame.range_mm)
        self.stats.frames_out += 1
        out.append(
            LidarScan(
                frame_id=frame.frame_id,
                timestamps_ns=frame.timestamps_ns,
                range_m=np.asarray(destaggered_mm, dtype=np.float32) / np.float32(1000.0),
                received_monotonic_s=now_s,
            )
        )


class LidarReceiver:
    """Receives an Ouster sensor's lidar packets on UDP and assembles frames (see ``LidarFrameAssembler``).

    Non-blocking: ``poll()`` reads whatever is pending and returns immediately; call it from the control loop
    or a dedicated thread (not both).
    """

    def __init__(
        self,
        metadata_json_path: str | os.PathLike[str],
        host: str = "0.0.0.0",
        port: int = 7502,
        *,
        rcvbuf_bytes: int = _DEFAULT_RCVBUF_BYTES,
        max_datagrams_per_poll: int = _DEFAULT_MAX_DATAGRAMS_PER_POLL,
        resync_packets: int = 4,
        min_column_fraction: float = 0.75,
    ) -> None:
        """Reads the metadata and binds the UDP socket.

        Args:
            metadata_json_path: The sensor's metadata JSON file.
            host: Local address to bind ("0.0.0.0" for a real sensor on the vehicle network, "127.0.0.1" for
                SITL).
            port: Local UDP port (Ouster default 7502; 0 lets the OS choose, see ``port`` afterwards).
            rcvbuf_bytes: Requested socket receive buffer (the kernel may cap it at ``net.core.rmem_max``; the
                granted size is in ``rcvbuf_bytes``).
            max_datagrams_per_poll: Upper bound of datagrams read by one ``poll``.
            resync_packets: See ``LidarFrameAssembler``.
            min_column_fraction: See ``LidarFrameAssembler``.

        Raises:
            LidarMetadataError: If the metadata is missing or invalid.
            OSError: If the socket cannot be bound.
            ValueError: If ``min_column_fraction`` is not in (0, 1].
        """
        self.assembler = LidarFrameAssembler(
            load_sensor_info(metadata_json_path),
            resync_packets=resync_packets,
            min_column_fraction=min_column_fraction,
        )
        self.info = self.assembler.info
        self._max_datagrams = max_datagrams_per_poll
        self._buf = bytearray(_MAX_UDP_PAYLOAD)
        self._view = memoryview(self._buf)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            sock.bind((host, port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock: socket.socket | None = sock
        self.port: int = int(sock.getsockname()[1])
        # Linux reports twice the bookkeeping-inclusive size it granted; it is what the kernel will queue.
        self.rcvbuf_bytes: int = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))

    @property
    def stats(self) -> LidarReceiverStats:
        """Counters (shared with the assembler)."""
        return self.assembler.stats

    def poll(self) -> list[LidarScan]:
        """Reads every pending datagram and returns the frames completed by them, oldest first.

        Returns:
            Frames, complete or partial (possibly none). Bad packets are dropped and counted in ``stats``.
        """
        out: list[LidarScan] = []
        sock = self._sock
        if sock is None:
            return out
        for _ in range(self._max_datagrams):
            try:
                n = sock.recv_into(self._buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.stats.socket_errors += 1
                break
            now_s = time.monotonic()
            out.extend(self.assembler.add_packet_frames(np.frombuffer(self._view[:n], dtype=np.uint8), now_s))
        out.extend(self.assembler.expire(time.monotonic()))
        return out

    def decode_packets(
        self, packets: Iterable[bytes | bytearray | memoryview], received_monotonic_s: float | None = None
    ) -> list[LidarScan]:
        """Feeds packets that did not come through the socket (replay); see ``LidarFrameAssembler``.

        Args:
            packets: Raw UDP payloads in arrival order.
            received_monotonic_s: Receive time to stamp them with (default now).

        Returns:
            Frames, oldest first.
        """
        return self.assembler.decode_packets(packets, received_monotonic_s)

    def pixel_timestamps_ns(self, scan: LidarScan) -> npt.NDArray[np.int64]:
        """Per-pixel measurement times of a destaggered scan; see ``LidarFrameAssembler``."""
        return self.assembler.pixel_timestamps_ns(scan)

    @property
    def frame_period_s(self) -> float:
        """Duration of one revolution according to the metadata."""
        return 1.0 / float(self.info.format.fps)

    def close(self) -> None:
        """Closes the socket (idempotent)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> LidarReceiver:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
