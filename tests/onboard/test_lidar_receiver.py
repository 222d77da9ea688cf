"""Tests of the onboard Ouster packet receiver against packets from the simulated OS1 (sim_bridge.lidar).

The expected ranges are the simulator's own frames (``SimLidarFrame.range_m_destaggered``): what the receiver
reassembles from the UDP packets must be bit-identical to what the simulator measured.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import numpy.typing as npt
import ouster.sdk.core as core
import pytest

from onboard.io.lidar_receiver import (
    LidarFrameAssembler,
    LidarMetadataError,
    LidarReceiver,
    load_sensor_info,
)
from onboard.messages import LidarScan
from sim_bridge.lidar import (
    LidarConfig,
    LidarUdpSender,
    SimLidarFrame,
    SimulatedOusterLidar,
    write_metadata,
)

_SCENE_XML = """
<mujoco model="receiver_test">
  <option timestep="0.001" gravity="0 0 0"/>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1"/>
    <geom name="wall" type="box" pos="0 3.1 1" size="20 0.1 1"/>
    <geom name="ball" type="sphere" pos="-3 -2 1" size="0.5"/>
    <body name="vehicle" pos="0 0 1">
      <freejoint/>
      <geom name="hull" type="box" size="0.1 0.1 0.03" mass="1" contype="0" conaffinity="0"/>
      <site name="lidar" pos="0 0 0.05"/>
    </body>
  </worldbody>
</mujoco>
"""
_STEP_NS = 1_000_000


@dataclass(frozen=True)
class SimRun:
    """Packets of a few complete simulated frames, grouped by frame, and the frames themselves."""

    info: core.SensorInfo
    packets: list[list[bytes]]  # packets[i] = the packets of frames[i], in wire order
    frames: list[SimLidarFrame]


def _simulate(config: LidarConfig | None = None, n_frames: int = 3, start_ns: int = 0) -> SimRun:
    model = mujoco.MjModel.from_xml_string(_SCENE_XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    lidar = SimulatedOusterLidar(model, data, config, rng=np.random.default_rng(7))
    pf = core.PacketFormat(lidar.info)
    by_frame: dict[int, list[bytes]] = {}
    frames: list[SimLidarFrame] = []
    t_ns = start_ns
    while len(frames) < n_frames:
        for payload in lidar.advance(t_ns):
            by_frame.setdefault(int(pf.frame_id(np.frombuffer(payload, dtype=np.uint8))), []).append(payload)
        frames.extend(lidar.completed_frames())
        t_ns += _STEP_NS
    frames = frames[:n_frames]
    return SimRun(lidar.info, [by_frame[f.frame_id] for f in frames], frames)


@pytest.fixture(scope="module")
def sim() -> SimRun:
    return _simulate()


@pytest.fixture()
def metadata_path(tmp_path: Path, sim: SimRun) -> Path:
    return write_metadata(tmp_path / "os1.json", sim.info)


def _assert_same_frame(scan: LidarScan, frame: SimLidarFrame) -> None:
    assert scan.frame_id == frame.frame_id
    assert scan.range_m.dtype == np.float32
    assert scan.range_m.shape == frame.range_m_destaggered.shape
    np.testing.assert_array_equal(scan.range_m, frame.range_m_destaggered)
    np.testing.assert_array_equal(scan.timestamps_ns, frame.timestamps_ns.astype(np.int64))


def _poll_until(
    receiver: LidarReceiver, done: Callable[[list[LidarScan]], bool], timeout_s: float = 2.0
) -> list[LidarScan]:
    scans: list[LidarScan] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        scans.extend(receiver.poll())
        if done(scans):
            break
        time.sleep(0.002)
    return scans


def _send_paced(sender: LidarUdpSender, receiver: LidarReceiver, payloads: list[bytes]) -> list[LidarScan]:
    """Sends in small bursts with polls in between, as a sensor streams (the socket buffer never fills)."""
    scans: list[LidarScan] = []
    for i in range(0, len(payloads), 4):
        assert sender.send_all(payloads[i : i + 4]) == len(payloads[i : i + 4])
        time.sleep(0.0005)
        scans.extend(receiver.poll())
    return scans


# -------------------------------------------------------------------------------------------- loopback


@pytest.mark.network
def test_loopback_frames_are_the_simulated_ranges(metadata_path: Path, sim: SimRun) -> None:
    with (
        LidarReceiver(metadata_path, host="127.0.0.1", port=0) as rx,
        LidarUdpSender("127.0.0.1", rx.port) as tx,
    ):
        assert rx.port != 0
        scans = _send_paced(tx, rx, [p for frame in sim.packets for p in frame])
        scans += _poll_until(rx, lambda s: len(s) + len(scans) >= len(sim.frames))
    assert len(scans) == len(sim.frames)
    for scan, frame in zip(scans, sim.frames, strict=True):
        _assert_same_frame(scan, frame)
        assert not scan.range_m.flags.writeable
    assert rx.stats.frames_out == 3
    assert rx.stats.received == sum(len(p) for p in sim.packets)
    assert rx.stats.incomplete_frames == rx.stats.wrong_size == rx.stats.duplicates == 0
    # Receive times are local monotonic and ordered.
    times = [s.received_monotonic_s for s in scans]
    assert times == sorted(times) and times[-1] <= time.monotonic()


@pytest.mark.network
def test_loopback_garbage_is_dropped_and_counted(metadata_path: Path, sim: SimRun) -> None:
    rng = np.random.default_rng(3)
    packet_size = len(sim.packets[0][0])
    garbage = [
        b"",
        b"\x00",
        rng.bytes(100),
        rng.bytes(packet_size - 1),
        rng.bytes(packet_size + 1),
        rng.bytes(9000),
    ]
    stream = list(sim.packets[0])
    for i, g in enumerate(garbage):
        stream.insert(3 * i + 1, g)
    with (
        LidarReceiver(metadata_path, host="127.0.0.1", port=0) as rx,
        LidarUdpSender("127.0.0.1", rx.port) as tx,
    ):
        scans = _send_paced(tx, rx, stream)
        scans += _poll_until(rx, lambda s: len(s) + len(scans) >= 1)
    assert len(scans) == 1
    _assert_same_frame(scans[0], sim.frames[0])
    assert rx.stats.wrong_size == len(garbage)
    assert rx.stats.received == len(stream)


# -------------------------------------------------------------------------------------------- packet loss


def _without_slots(info: core.SensorInfo, frame: SimLidarFrame, slots: list[int]) -> npt.NDArray[np.float32]:
    """The simulated frame's destaggered ranges with the columns of ``slots`` as no return (range 0)."""
    cpp = int(info.format.columns_per_packet)
    staggered = frame.range_mm.copy()
    for slot in slots:
        staggered[:, slot * cpp : (slot + 1) * cpp] = 0
    return np.asarray(core.destagger(info, staggered), dtype=np.float32) / np.float32(1000.0)


def test_missing_packet_gives_a_partial_frame_with_no_return_columns(sim: SimRun) -> None:
    asm = LidarFrameAssembler(sim.info)
    frame0 = sim.packets[0][:5] + sim.packets[0][6:]
    assert asm.decode_packets(frame0) == []
    # Frame 0 waits for its missing packet (it may be reordered) until frame 1 has 4 packets.
    assert asm.decode_packets(sim.packets[1][:3]) == []
    scans = asm.decode_packets(sim.packets[1][3:])
    assert [s.frame_id for s in scans] == [sim.frames[0].frame_id, sim.frames[1].frame_id]
    partial = scans[0]
    np.testing.assert_array_equal(partial.range_m, _without_slots(sim.info, sim.frames[0], [5]))
    assert np.count_nonzero(partial.range_m) < np.count_nonzero(sim.frames[0].range_m_destaggered)
    # The missing columns get the frame's nominal column times (to the ns, rounding aside): the frame
    # registers like a complete one.
    np.testing.assert_allclose(
        partial.timestamps_ns, sim.frames[0].timestamps_ns.astype(np.int64), rtol=0, atol=1
    )
    _assert_same_frame(scans[1], sim.frames[1])
    assert asm.stats.frames_out == 2
    assert asm.stats.frames_partial == 1
    assert asm.stats.packets_missing == 1
    assert asm.stats.incomplete_frames == 0
    # The missing packet arriving after all is late (not a duplicate); a copy of one it had is a duplicate.
    assert asm.decode_packets([sim.packets[0][5]]) == []
    assert asm.stats.late_frames == 1
    assert asm.decode_packets([sim.packets[0][4]]) == []
    assert asm.stats.duplicates == 1


@pytest.mark.parametrize(
    ("kept", "min_fraction", "emitted"),
    [
        (24, 0.75, True),  # 24 of 32 packets = 75 % of the columns: just enough
        (23, 0.75, False),  # 71.9 %: dropped
        (31, 1.0, False),  # complete frames only
        (10, 0.3, True),
    ],
)
def test_partial_frame_threshold(sim: SimRun, kept: int, min_fraction: float, emitted: bool) -> None:
    asm = LidarFrameAssembler(sim.info, min_column_fraction=min_fraction)
    rng = np.random.default_rng(kept)
    keep = sorted(rng.choice(len(sim.packets[0]), size=kept, replace=False).tolist())
    scans = asm.decode_packets([sim.packets[0][i] for i in keep] + sim.packets[1])
    assert [s.frame_id for s in scans] == ([sim.frames[0].frame_id] if emitted else []) + [
        sim.frames[1].frame_id
    ]
    assert asm.stats.frames_partial == int(emitted)
    assert asm.stats.packets_missing == (len(sim.packets[0]) - kept if emitted else 0)
    assert asm.stats.incomplete_frames == int(not emitted)
    if emitted:
        lost = sorted(set(range(len(sim.packets[0]))) - set(keep))
        np.testing.assert_array_equal(scans[0].range_m, _without_slots(sim.info, sim.frames[0], lost))


def test_bad_min_column_fraction_is_refused(sim: SimRun) -> None:
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match="min_column_fraction"):
            LidarFrameAssembler(sim.info, min_column_fraction=bad)


def test_steady_packet_loss(sim: SimRun) -> None:
    """Every 10th packet lost (3-4 per frame): every frame arrives, partial; every 3rd: none does."""
    stream = [p for frame in sim.packets for p in frame]
    asm = LidarFrameAssembler(sim.info)
    scans = asm.decode_packets([p for i, p in enumerate(stream) if i % 10 != 9], received_monotonic_s=10.0)
    scans += asm.expire(10.0 + 0.25)  # the last frame has no successor: it goes out when it times out
    assert [s.frame_id for s in scans] == [f.frame_id for f in sim.frames]
    assert asm.stats.frames_partial == 3 and asm.stats.packets_missing == len(stream) // 10
    asm = LidarFrameAssembler(sim.info)
    scans = asm.decode_packets([p for i, p in enumerate(stream) if i % 3 != 2], received_monotonic_s=10.0)
    scans += asm.expire(10.0 + 0.25)
    assert scans == [] and asm.stats.incomplete_frames == 3 and asm.stats.frames_partial == 0


def test_frame_never_completed_is_expired(sim: SimRun) -> None:
    asm = LidarFrameAssembler(sim.info)
    assert asm.decode_packets(sim.packets[0][:-1], received_monotonic_s=100.0) == []
    assert asm.expire(100.05) == []
    assert asm.stats.incomplete_frames == asm.stats.frames_out == 0
    # More than two frame periods after its first packet: given up, and 31 of 32 packets are enough.
    (scan,) = asm.expire(100.0 + 2.5 * 0.1)
    assert scan.frame_id == sim.frames[0].frame_id and scan.received_monotonic_s == 100.25
    assert asm.stats.frames_partial == 1
    # Its last packet now arrives too late.
    assert asm.decode_packets(sim.packets[0][-1:], received_monotonic_s=100.3) == []
    assert asm.stats.late_frames == 1
    # A frame with too few packets times out without being emitted.
    assert asm.decode_packets(sim.packets[1][:10], received_monotonic_s=100.4) == []
    assert asm.expire(100.4 + 2.5 * 0.1) == []
    assert asm.stats.incomplete_frames == 1


@pytest.mark.network
def test_loopback_partial_frames_come_out_of_poll(metadata_path: Path, sim: SimRun) -> None:
    with (
        LidarReceiver(metadata_path, host="127.0.0.1", port=0) as rx,
        LidarUdpSender("127.0.0.1", rx.port) as tx,
    ):
        stream = [p for i, p in enumerate(p for frame in sim.packets for p in frame) if i % 10 != 9]
        scans = _send_paced(tx, rx, stream)
        # The last frame has no successor: poll's expiry gives it up, partial, after two frame periods.
        scans += _poll_until(rx, lambda s: len(s) + len(scans) >= len(sim.frames))
    assert [s.frame_id for s in scans] == [f.frame_id for f in sim.frames]
    assert rx.stats.frames_partial == 3 and rx.stats.incomplete_frames == 0


# ------------------------------------------------------------------------------------ order, duplicates


def test_reordered_and_duplicated_packets(sim: SimRun) -> None:
    rng = np.random.default_rng(11)
    asm = LidarFrameAssembler(sim.info)
    frame0 = [sim.packets[0][i] for i in rng.permutation(len(sim.packets[0]))]
    frame0.insert(7, frame0[2])  # exact duplicate
    # A duplicate of an already placed slot whose ranges differ must not overwrite the first copy.
    corrupted = bytearray(frame0[0])
    pf = core.PacketFormat(sim.info)
    corrupted[-200:-100] = bytes(100)
    assert pf.frame_id(np.frombuffer(bytes(corrupted), dtype=np.uint8)) == sim.frames[0].frame_id
    frame0.insert(9, bytes(corrupted))
    # The first packet of frame 1 overtakes the last packet of frame 0.
    last = frame0.pop()
    stream = [*frame0, sim.packets[1][0], last, *sim.packets[1][1:]]
    scans = asm.decode_packets(stream)
    assert [s.frame_id for s in scans] == [f.frame_id for f in sim.frames[:2]]
    _assert_same_frame(scans[0], sim.frames[0])
    _assert_same_frame(scans[1], sim.frames[1])
    assert asm.stats.duplicates == 2
    assert asm.stats.incomplete_frames == 0


def test_packets_of_emitted_or_abandoned_frames_are_dropped(sim: SimRun) -> None:
    asm = LidarFrameAssembler(sim.info)
    scans = asm.decode_packets(sim.packets[0] + sim.packets[1][:10])
    assert len(scans) == 1
    # A copy of a packet of the emitted frame: a duplicate, and frame 1 is not disturbed.
    assert asm.decode_packets([sim.packets[0][4]]) == []
    assert asm.stats.duplicates == 1
    # Frame 2 starts and completes while frame 1 is still missing packets: frame 1 is given up...
    scans = asm.decode_packets(sim.packets[2])
    assert [s.frame_id for s in scans] == [sim.frames[2].frame_id]
    assert asm.stats.incomplete_frames == 1
    # ...and its remaining packets are late.
    assert asm.decode_packets(sim.packets[1][10:12]) == []
    assert asm.stats.late_frames == 2
    _assert_same_frame(scans[0], sim.frames[2])


# -------------------------------------------------------------------------------------------- wrong frame ids


def _with_frame_id(info: core.SensorInfo, payload: bytes, frame_id: int) -> bytes:
    pf = core.PacketFormat(info)
    packet = core.LidarPacket(pf)
    packet.buf[:] = np.frombuffer(payload, dtype=np.uint8)
    pf.set_frame_id(packet, frame_id)
    out = bytes(packet.buf)
    assert pf.frame_id(np.frombuffer(out, dtype=np.uint8)) == frame_id
    return out


def test_wrong_frame_id_is_dropped(sim: SimRun) -> None:
    asm = LidarFrameAssembler(sim.info)
    fid0 = sim.frames[0].frame_id
    stream = list(sim.packets[0])
    # A corrupted frame id inside frame 0 (its timestamps say frame 0): neither opens a frame nor disturbs it.
    for k, bad_id in enumerate((fid0 + 1000, fid0 + 1, (fid0 - 3) % 65536)):
        stream.insert(4 + k, _with_frame_id(sim.info, sim.packets[0][10 + k], bad_id))
    scans = asm.decode_packets(stream)
    assert len(scans) == 1
    _assert_same_frame(scans[0], sim.frames[0])
    assert asm.stats.wrong_frame_id == 3
    assert asm.stats.incomplete_frames == 0
    # The stream goes on normally.
    assert [s.frame_id for s in asm.decode_packets(sim.packets[1])] == [sim.frames[1].frame_id]


def test_sensor_restart_is_followed(sim: SimRun) -> None:
    asm = LidarFrameAssembler(sim.info, resync_packets=4)
    assert len(asm.decode_packets([p for f in sim.packets for p in f])) == 3
    # The same sensor restarted: frame ids jump to 500 and its clock starts again near zero.
    restarted = _simulate(LidarConfig(initial_frame_id=500), n_frames=3)
    scans = asm.decode_packets([p for f in restarted.packets for p in f])
    assert asm.stats.resyncs == 1
    assert asm.stats.wrong_frame_id == 3  # the packets before the fourth confirmed the discontinuity
    # The frame during which the resync happened lacks the 3 packets that confirmed it (partial); the
    # following ones come out exact.
    assert [s.frame_id for s in scans] == [500, 501, 502]
    np.testing.assert_array_equal(scans[0].range_m, _without_slots(sim.info, restarted.frames[0], [0, 1, 2]))
    assert asm.stats.frames_partial == 1 and asm.stats.packets_missing == 3
    _assert_same_frame(scans[1], restarted.frames[1])
    _assert_same_frame(scans[2], restarted.frames[2])


def test_sensor_restart_from_zero_is_followed() -> None:
    """Frame ids and clock both start again from zero (as at power-up): consistent, but no late packets."""
    before = _simulate(LidarConfig(initial_frame_id=300), n_frames=2, start_ns=30_000_000_000)
    asm = LidarFrameAssembler(before.info, resync_packets=4)
    assert [s.frame_id for s in asm.decode_packets([p for f in before.packets for p in f])] == [300, 301]
    restarted = _simulate(LidarConfig(initial_frame_id=0), n_frames=3)
    scans = asm.decode_packets([p for f in restarted.packets for p in f])
    assert asm.stats.resyncs == 1 and asm.stats.late_frames == 0
    assert asm.stats.wrong_frame_id == 3
    assert [s.frame_id for s in scans] == [0, 1, 2]
    _assert_same_frame(scans[1], restarted.frames[1])
    _assert_same_frame(scans[2], restarted.frames[2])


def test_frame_id_wraps(sim: SimRun) -> None:
    wrap = _simulate(LidarConfig(initial_frame_id=65535), n_frames=2)
    asm = LidarFrameAssembler(wrap.info)
    scans = asm.decode_packets([p for f in wrap.packets for p in f])
    assert [s.frame_id for s in scans] == [65535, 0]
    _assert_same_frame(scans[1], wrap.frames[1])


# ------------------------------------------------------------------------------------ profiles, metadata


def test_other_profile_is_wrong_size(sim: SimRun) -> None:
    other = _simulate(LidarConfig(udp_profile="RNG19_RFL8_SIG16_NIR16"), n_frames=1)
    asm = LidarFrameAssembler(sim.info)
    assert asm.decode_packets(other.packets[0]) == []
    assert asm.stats.wrong_size == len(other.packets[0])


def test_non_legacy_profile_and_foreign_sensor(tmp_path: Path) -> None:
    cfg = LidarConfig(udp_profile="RNG19_RFL8_SIG16_NIR16", beams=16)
    run = _simulate(cfg, n_frames=2)
    asm = LidarFrameAssembler.from_metadata(write_metadata(tmp_path / "rng19.json", run.info))
    scans = asm.decode_packets(run.packets[0])
    assert len(scans) == 1
    _assert_same_frame(scans[0], run.frames[0])
    # Same format, another unit (serial number): refused.
    foreign = _simulate(LidarConfig(udp_profile="RNG19_RFL8_SIG16_NIR16", beams=16, serial_number=12345), 1)
    assert asm.decode_packets(foreign.packets[0]) == []
    assert asm.stats.wrong_sensor == len(foreign.packets[0])


def test_right_size_random_bytes_never_crash(sim: SimRun) -> None:
    rng = np.random.default_rng(5)
    asm = LidarFrameAssembler(sim.info)
    size = len(sim.packets[0][0])
    assert asm.decode_packets([rng.bytes(size) for _ in range(50)]) == []
    assert asm.stats.frames_out == 0
    # Random measurement ids are never one packet slot of the frame.
    assert asm.stats.malformed >= 45


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "not found"),
        ("{not json", "not valid JSON"),
        ("[1, 2]", "does not hold a JSON object"),
        ('{"hello": "world"}', "not valid Ouster sensor metadata"),
    ],
)
def test_bad_metadata_is_refused_clearly(tmp_path: Path, content: str | None, message: str) -> None:
    path = tmp_path / "meta.json"
    if content is not None:
        path.write_text(content, encoding="utf-8")
    with pytest.raises(LidarMetadataError, match=message) as info:
        LidarReceiver(path, host="127.0.0.1", port=0)
    assert str(path) in str(info.value)


def test_truncated_metadata_is_refused(tmp_path: Path, metadata_path: Path) -> None:
    text = metadata_path.read_text(encoding="utf-8")
    bad = tmp_path / "truncated.json"
    bad.write_text(text[: len(text) // 2], encoding="utf-8")
    with pytest.raises(LidarMetadataError, match="not valid JSON"):
        load_sensor_info(bad)


def test_pixel_timestamps_follow_the_destagger_shift(sim: SimRun) -> None:
    asm = LidarFrameAssembler(sim.info)
    scan = asm.decode_packets(sim.packets[0])[0]
    pixel_ts = asm.pixel_timestamps_ns(scan)
    shift = np.asarray(sim.info.format.pixel_shift_by_row)
    w = scan.range_m.shape[1]
    for r in (0, 1, 2, 3, 63):
        expected = scan.timestamps_ns[(np.arange(w) - shift[r]) % w]
        np.testing.assert_array_equal(pixel_ts[r], expected)
    # And the destaggered staggered-range image agrees with that mapping.
    staggered = sim.frames[0].range_mm
    r = 1
    j = 100
    c = (j - shift[r]) % w
    assert scan.range_m[r, j] == np.float32(staggered[r, c]) / np.float32(1000.0)


@pytest.mark.network
def test_receiver_socket_options(metadata_path: Path) -> None:
    with LidarReceiver(metadata_path, host="127.0.0.1", port=0, rcvbuf_bytes=1 << 20) as rx:
        assert rx.rcvbuf_bytes > 0
        assert rx.poll() == []  # nothing pending: returns at once
        assert rx.frame_period_s == pytest.approx(0.1)
    # Closed receivers poll nothing and do not raise.
    assert rx.poll() == []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        taken = s.getsockname()[1]
        with pytest.raises(OSError):
            LidarReceiver(metadata_path, host="127.0.0.1", port=taken)
