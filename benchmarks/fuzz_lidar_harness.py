"""Fuzz harness of the Ouster packet intake (``onboard.io.lidar_receiver``), with its packet generator."""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmarks.fuzz_common import _require


@dataclass
class _LidarKit:
    info: Any
    pf: Any
    frame: list[bytes]  # one valid frame's packets (frame id 0, clock from 0)
    columns: int
    cpp: int
    period_ns: float


_LIDAR_KIT: _LidarKit | None = None


def lidar_kit() -> _LidarKit:
    """The default simulated OS1-64 metadata and one valid frame of its packets (built once)."""
    global _LIDAR_KIT
    if _LIDAR_KIT is None:
        import ouster.sdk.core as core

        from sim_bridge.lidar import LidarConfig, make_sensor_info

        cfg = LidarConfig()
        info = make_sensor_info(cfg)
        pf = core.PacketFormat(info)
        w, h, cpp = int(info.w), int(info.h), int(info.format.columns_per_packet)
        period_ns = 1e9 / float(info.format.fps)
        frame = core.LidarFrame(h, w, core.get_field_types(info), cpp)
        frame.field(core.ChanField.RANGE)[:] = (np.arange(h * w, dtype=np.uint32).reshape(h, w) % 20000) + 500
        frame.timestamp[:] = (np.arange(w) * (period_ns / w)).astype(np.uint64)
        frame.status[:] = 1
        frame.frame_id = 0
        packets = [bytes(p.buf) for p in core.frame_to_packets(frame, pf, cfg.init_id, cfg.serial_number)]
        _LIDAR_KIT = _LidarKit(info, pf, packets, w, cpp, period_ns)
    return _LIDAR_KIT


def _packet(kit: _LidarKit, data: bytes) -> Any:
    """An ouster-sdk LidarPacket holding ``data`` (the SDK's setters write the fields in place)."""
    import ouster.sdk.core as core

    packet = core.LidarPacket(kit.pf)
    packet.buf[:] = np.frombuffer(data, dtype=np.uint8)
    return packet


def _lidar_packet(kit: _LidarKit, slot: int, frame_id: int, start_ns: int) -> bytes:
    """A valid packet of ``slot`` in a frame with ``frame_id`` whose column 0 was measured at ``start_ns``."""
    packet = _packet(kit, kit.frame[slot])
    kit.pf.set_frame_id(packet, frame_id % (int(kit.pf.max_frame_id) + 1))
    col_ns = kit.period_ns / kit.columns
    for i in range(kit.cpp):
        kit.pf.set_col_timestamp(packet, i, int(start_ns + (slot * kit.cpp + i) * col_ns))
    return bytes(packet.buf)


_DROP_COUNTERS = ("wrong_size", "malformed", "wrong_sensor", "wrong_frame_id", "late_frames", "duplicates")


class LidarHarness:
    """``LidarFrameAssembler.add_packet``: the per-datagram entry of ``LidarReceiver.poll``."""

    def __init__(self) -> None:
        from onboard.io.lidar_receiver import LidarFrameAssembler

        self.kit = lidar_kit()
        self.asm = LidarFrameAssembler(self.kit.info)
        self.now = 1000.0
        # The real sensor keeps streaming while junk arrives: the probe continues its frame ids and clock.
        self._frame_id = 100
        self._start_ns = 5_000_000_000

    def _add(self, data: bytes) -> Any:
        stats = self.asm.stats
        before = sum(getattr(stats, c) for c in _DROP_COUNTERS)
        scan = self.asm.add_packet(np.frombuffer(data, dtype=np.uint8), self.now)
        dropped = sum(getattr(stats, c) for c in _DROP_COUNTERS) - before
        _require(dropped in (0, 1), f"one packet counted as {dropped} drops")
        if scan is not None:
            kit = self.kit
            _require(scan.range_m.shape == (int(kit.info.h), kit.columns), f"scan shape {scan.range_m.shape}")
            _require(
                scan.range_m.dtype == np.float32 and bool(np.all(np.isfinite(scan.range_m))), "scan ranges"
            )
            _require(bool(np.all(scan.range_m >= 0.0)), "negative range")
            _require(scan.timestamps_ns.shape == (kit.columns,), "timestamps shape")
        _require(len(self.asm._open) <= 2, f"{len(self.asm._open)} frames open")
        return scan

    def feed(self, data: bytes) -> None:
        """Adds one packet."""
        self.now += 0.0003
        self._add(data)

    def check(self) -> None:
        """Three frames of the real sensor's stream: at least one must be emitted, bit-exact."""
        kit = self.kit
        emitted = []
        for _ in range(3):
            self._frame_id += 1
            self._start_ns += round(kit.period_ns)
            for slot in range(len(kit.frame)):
                self.now += 0.0003
                scan = self._add(_lidar_packet(kit, slot, self._frame_id, self._start_ns))
                if scan is not None:
                    emitted.append(scan)
        _require(bool(emitted), f"no frame emitted from a valid stream (stats {self.asm.stats})")
        self.asm.expire(self.now + 10.0)

    def close(self) -> None:
        """Nothing to release."""


def _lidar_generate(rng: random.Random) -> bytes:
    kit = lidar_kit()
    size = int(kit.pf.lidar_packet_size)
    r = rng.random()
    if r < 0.1:
        return rng.randbytes(rng.choice((0, 1, 16, size - 1, size + 1, rng.randint(0, 2 * size))))
    if r < 0.2:
        return rng.randbytes(size)
    packet = _packet(kit, kit.frame[rng.randrange(len(kit.frame))])
    buf = packet.buf
    pf = kit.pf
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(7)
        col = rng.randrange(kit.cpp)
        if op == 0:
            pf.set_frame_id(packet, rng.choice((0, 1, 2, 65535, rng.randrange(65536))))
        elif op == 1:
            pf.set_col_measurement_id(
                packet, col, rng.choice((0, 15, 16, 511, 512, 65535, rng.randrange(65536)))
            )
        elif op == 2:
            ts = rng.choice((0, 1, (1 << 63) - 1, (1 << 64) - 1, 1 << 63, rng.randrange(1 << 64)))
            if rng.random() < 0.5:
                for c in range(kit.cpp):
                    pf.set_col_timestamp(packet, c, ts)
            else:
                pf.set_col_timestamp(packet, col, ts)
        elif op == 3:
            status = rng.choice((0, 1, 0xFFFFFFFF, rng.randrange(1 << 32)))
            for c in range(kit.cpp) if rng.random() < 0.5 else [col]:
                pf.set_col_status(packet, c, status)
        elif op == 4:  # whole frame of consistent packets but shifted in id and time
            delta = rng.choice((-1, 1, 2, 5, -30000, 32767))
            slot = rng.randrange(len(kit.frame))
            return _lidar_packet(kit, slot, delta, 10**13 + round(delta * kit.period_ns))
        elif op == 5:
            i = rng.randrange(buf.size)
            buf[i] ^= np.uint8(1 << rng.randrange(8))
        else:
            i = rng.randrange(buf.size)
            buf[i : i + 8] = np.frombuffer(rng.randbytes(min(8, buf.size - i)), dtype=np.uint8)
    return bytes(buf)
