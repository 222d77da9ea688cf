"""Datagram mutators for ``FaultSpec.mutate``: corrupted LiDAR packets and MAVLink messages re-packed with
non-finite fields.

LiDAR mutators work on Ouster lidar packets through ``ouster.sdk.core.PacketFormat`` of the sensor's own
metadata (the frame id is written with the SDK's ``set_frame_id``), so they stay right for any profile the
simulator sends. MAVLink mutators parse each datagram with pymavlink, change fields of the chosen messages and
pack them again with the original system, component and sequence numbers (an unsigned link: a signed one
would, correctly, reject them), so the receiver sees well-formed frames with bad numbers in them.
"""

from __future__ import annotations

import json
import math
import os
import threading
from collections.abc import Mapping
from typing import Any

import numpy as np
import ouster.sdk.core as core

from hil.faults.proxy import Mutator

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2


def packet_format(metadata_json: str) -> core.PacketFormat:
    """Returns the packet format of a sensor described by its metadata JSON text."""
    return core.PacketFormat(core.SensorInfo(metadata_json))


def other_profile_packet_size(metadata_json: str, profile: str = "RNG19_RFL8_SIG16_NIR16") -> int:
    """Returns the lidar packet size the same sensor would send with another UDP profile."""
    doc = json.loads(metadata_json)
    doc["lidar_data_format"]["udp_profile_lidar"] = profile
    return int(core.PacketFormat(core.SensorInfo(json.dumps(doc))).lidar_packet_size)


class FrameIdMutator:
    """Rewrites the frame id of every packet of ``frames`` whole frames, then passes packets unchanged.

    The frame to corrupt starts at the next packet whose frame id differs from the one before (a frame
    boundary), so exactly whole frames are hit.

    Args:
        pf: the sensor's packet format.
        offset: added to the true frame id (mod 2^16).
        frames: how many consecutive frames to corrupt.
    """

    def __init__(self, pf: core.PacketFormat, offset: int = 1000, frames: int = 1) -> None:
        self._pf = pf
        self._offset = offset
        self._frames_left = frames
        self._last_id: int | None = None
        self._active_id: int | None = None
        self.packets_mutated = 0
        self._lock = threading.Lock()

    def __call__(self, data: bytes) -> list[bytes]:
        if len(data) != self._pf.lidar_packet_size:
            return [data]
        with self._lock:
            packet = core.LidarPacket(self._pf)
            packet.buf[:] = np.frombuffer(data, dtype=np.uint8)
            fid = int(self._pf.frame_id(packet.buf))
            boundary = self._last_id is not None and fid != self._last_id
            self._last_id = fid
            if self._active_id is not None and fid != self._active_id:
                self._active_id = None
                self._frames_left -= 1
            if self._active_id is None and boundary and self._frames_left > 0:
                self._active_id = fid
            if self._active_id is None:
                return [data]
            self._pf.set_frame_id(packet, (fid + self._offset) % (int(self._pf.max_frame_id) + 1))
            self.packets_mutated += 1
            return [bytes(packet.buf)]


def inject_wrong_size(every: int = 2, cut_bytes: int = 100) -> Mutator:
    """Every ``every``-th packet is followed by a truncated copy of itself (the original still passes)."""
    count = [0]

    def mutate(data: bytes) -> list[bytes]:
        count[0] += 1
        return [data, data[:-cut_bytes]] if count[0] % every == 0 else [data]

    return mutate


def inject_other_profile(size_bytes: int, every: int = 2) -> Mutator:
    """Every ``every``-th packet is followed by a packet of another profile's size (its bytes re-used)."""
    count = [0]

    def mutate(data: bytes) -> list[bytes]:
        count[0] += 1
        if count[0] % every:
            return [data]
        other = (data * (size_bytes // max(len(data), 1) + 1))[:size_bytes]
        return [data, other]

    return mutate


class MavlinkFieldMutator:
    """Re-packs chosen MAVLink messages with chosen field values (NaN, inf, ...), the rest untouched.

    Args:
        fields: message type -> {field name: value}; array fields take an index, e.g. ``"q[0]"``.
    """

    def __init__(self, fields: Mapping[str, Mapping[str, float]]) -> None:
        self._fields = {k: dict(v) for k, v in fields.items()}
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._packers: dict[tuple[int, int], Any] = {}
        self.messages_mutated = 0
        self._lock = threading.Lock()

    def __call__(self, data: bytes) -> list[bytes]:
        with self._lock:
            try:
                msgs = self._parser.parse_buffer(data) or []
            except Exception:
                return [data]
            finally:
                self._parser.buf = bytearray()
                self._parser.buf_index = 0
            if not msgs or not any(m.get_type() in self._fields for m in msgs):
                return [data]
            out = bytearray()
            for m in msgs:
                changes = self._fields.get(m.get_type())
                if changes is None:
                    out += m.get_msgbuf()
                    continue
                for name, value in changes.items():
                    if name.endswith("]"):
                        base, index = name[:-1].split("[")
                        values = list(getattr(m, base))
                        values[int(index)] = value
                        setattr(m, base, values)
                    else:
                        setattr(m, name, value)
                key = (m.get_srcSystem(), m.get_srcComponent())
                packer = self._packers.get(key)
                if packer is None:
                    packer = mavlink2.MAVLink(None, srcSystem=key[0], srcComponent=key[1])
                    self._packers[key] = packer
                packer.seq = m.get_seq()
                out += m.pack(packer)
                self.messages_mutated += 1
            return [bytes(out)]


NAN = math.nan
INF = math.inf
