"""Tests of the onboard MAVLink link against a tiny fake PX4 written here with pymavlink, over loopback UDP.

Expected ENU/FLU values are derived by hand in the comments from the NED/FRD values the fake sends; they are
never computed with onboard.frames.
"""

from __future__ import annotations

import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from onboard.io.autopilot_link import (
    PX4_MODES,
    AutopilotLink,
    CommandState,
    PollResult,
    load_signing_key,
    px4_custom_mode,
    px4_mode_name,
)

pytestmark = pytest.mark.network

C45 = math.cos(math.pi / 4)
_KEY = bytes(range(100, 132))


class FakeAutopilot:
    """PX4 as seen from the onboard link: speaks first from its own port, answers to the sender."""

    def __init__(self, link_port: int, sysid: int = 1, compid: int = 1, key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", link_port)
        self.key = key
        self.mav = self.encoder(sysid, compid)
        self.received: list[Any] = []

    def encoder(self, sysid: int, compid: int, sign: bool | None = None) -> mavlink2.MAVLink:
        mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        mav.robust_parsing = True
        if self.key is not None:
            mav.signing.secret_key = self.key
            mav.signing.link_id = 1
            mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
            mav.signing.sign_outgoing = True if sign is None else sign
        return mav

    def send(self, msg: Any, mav: mavlink2.MAVLink | None = None) -> None:
        self.sock.sendto(msg.pack(mav if mav is not None else self.mav), self.dest)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def heartbeat(self, base_mode: int = 29, custom_mode: int = 50593792, system_status: int = 3) -> Any:
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base_mode, custom_mode, system_status, 3
        )

    def drain(self) -> list[Any]:
        out: list[Any] = []
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                break
            msgs = self.mav.parse_buffer(data) or []
            for m in msgs:
                m._raw = data  # keep the wire bytes to inspect framing and signing
            out.extend(m for m in msgs if m.get_type() != "BAD_DATA")
        self.received.extend(out)
        return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture()
def link() -> Iterator[AutopilotLink]:
    lk = AutopilotLink("udpin:127.0.0.1:0")
    yield lk
    lk.close()


@pytest.fixture()
def fake(link: AutopilotLink) -> Iterator[FakeAutopilot]:
    addr = link.local_address
    assert addr is not None and addr[1] != 0
    fk = FakeAutopilot(addr[1])
    yield fk
    fk.close()


def _pump(link: AutopilotLink, until: Callable[[PollResult], bool], timeout_s: float = 2.0) -> PollResult:
    total = PollResult()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        total.merge(link.poll())
        if until(total):
            break
        time.sleep(0.002)
    return total


def _fake_wait(
    fake: FakeAutopilot, msg_type: str, timeout_s: float = 2.0, link: AutopilotLink | None = None
) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if link is not None:
            link.poll()
        for m in fake.drain():
            if m.get_type() == msg_type:
                return m
        time.sleep(0.002)
    raise AssertionError(f"fake autopilot received no {msg_type}")


# -------------------------------------------------------------------------------------------- telemetry


def test_telemetry_is_converted_to_enu_flu(link: AutopilotLink, fake: FakeAutopilot) -> None:
    fake.send(fake.heartbeat(base_mode=157, custom_mode=px4_custom_mode(6), system_status=4))
    fake.send(mavlink2.MAVLink_extended_sys_state_message(0, mavlink2.MAV_LANDED_STATE_IN_AIR))
    # Level, heading east (90 deg clockwise from north): q_ned_frd = (cos 45, 0, 0, sin 45).
    fake.send(
        mavlink2.MAVLink_attitude_quaternion_message(1500, C45, 0.0, 0.0, C45, 0.1, 0.2, 0.3, [0, 0, 0, 0])
    )
    # 1 m north, 2 m east, 3 m up (z down = -3); moving 0.5 north, 0.25 west, 0.1 down.
    fake.send(mavlink2.MAVLink_local_position_ned_message(1520, 1.0, 2.0, -3.0, 0.5, -0.25, 0.1))
    fake.send(
        mavlink2.MAVLink_highres_imu_message(
            1_530_000, 0.0, 0.5, -9.81, 0.01, 0.02, 0.03, 0, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    fake.send(mavlink2.MAVLink_statustext_message(mavlink2.MAV_SEVERITY_INFO, b"Takeoff detected", 0, 0))
    res = _pump(link, lambda r: bool(r.attitude and r.position and r.imu and r.status_texts))

    assert res.status is not None
    assert res.status.armed and res.status.mode_name == "OFFBOARD" and res.status.custom_mode == 393216
    assert res.status.system_status == 4 and res.status.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR
    assert link.status == res.status

    att = res.attitude[0]
    assert att.time_s == pytest.approx(1.5)
    assert 0.0 < att.received_monotonic_s <= time.monotonic()
    # Body forward pointing east is ENU yaw 0: the identity (up to sign).
    assert abs(abs(att.quat_enu_flu[0]) - 1.0) < 1e-9
    # FRD rates (p, q, r) = (0.1, 0.2, 0.3) are FLU (0.1, -0.2, -0.3): y and z axes flip.
    np.testing.assert_allclose(att.rates_flu_rad_s, [0.1, -0.2, -0.3], atol=1e-7)

    pos = res.position[0]
    assert pos.source == "LOCAL_POSITION_NED" and pos.time_s == pytest.approx(1.52)
    np.testing.assert_allclose(pos.position_enu_m, [2.0, 1.0, 3.0])  # (east, north, up)
    np.testing.assert_allclose(pos.velocity_enu_m_s, [-0.25, 0.5, -0.1], atol=1e-7)

    imu = res.imu[0]
    assert imu.time_s == pytest.approx(1.53)
    # Level at rest the accelerometer reads -g on FRD z (pointing down), i.e. +g on FLU z; y flips too.
    np.testing.assert_allclose(imu.accel_flu_m_s2, [0.0, -0.5, 9.81], atol=1e-6)
    np.testing.assert_allclose(imu.gyro_flu_rad_s, [0.01, -0.02, -0.03], atol=1e-7)
    assert res.status_texts[0].text == "Takeoff detected"


def _rotate(q: np.ndarray, v: list[float]) -> np.ndarray:
    """Rotates v by the unit quaternion q (w, x, y, z): q v q*, written out independently of onboard.frames."""
    w, x, y, z = q
    u = np.array([x, y, z])
    vv = np.asarray(v, dtype=float)
    return vv + 2.0 * w * np.cross(u, vv) + 2.0 * np.cross(u, np.cross(u, vv))


def test_attitude_with_roll_keeps_the_physical_axes(link: AutopilotLink, fake: FakeAutopilot) -> None:
    # Heading north, rolled 30 deg right wing down: q_ned_frd = (cos 15, sin 15, 0, 0).
    c15, s15 = math.cos(math.radians(15)), math.sin(math.radians(15))
    fake.send(fake.heartbeat())
    fake.send(
        mavlink2.MAVLink_attitude_quaternion_message(10, c15, s15, 0.0, 0.0, 0.0, 0.0, 0.0, [0, 0, 0, 0])
    )
    res = _pump(link, lambda r: bool(r.attitude))
    q = res.attitude[0].quat_enu_flu
    # Body forward points north = ENU +y; body up tilts 30 deg towards the lowered right wing, which points east.
    np.testing.assert_allclose(_rotate(q, [1, 0, 0]), [0.0, 1.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(_rotate(q, [0, 0, 1]), [0.5, 0.0, math.sqrt(3) / 2], atol=1e-7)


def test_odometry_with_body_velocity(link: AutopilotLink, fake: FakeAutopilot) -> None:
    fake.send(fake.heartbeat())
    nan = float("nan")
    odo = mavlink2.MAVLink_odometry_message(
        2_000_000,
        mavlink2.MAV_FRAME_LOCAL_NED,
        mavlink2.MAV_FRAME_BODY_FRD,
        4.0,
        5.0,
        -6.0,
        [C45, 0.0, 0.0, C45],  # heading east
        1.0,
        0.0,
        0.0,  # 1 m/s forward = east
        nan,
        nan,
        nan,
        [nan] * 21,
        [nan] * 21,
        0,
        mavlink2.MAV_ESTIMATOR_TYPE_AUTOPILOT,
        100,
    )
    fake.send(odo)
    odo_bad = mavlink2.MAVLink_odometry_message(
        2_000_100, mavlink2.MAV_FRAME_BODY_FRD, 1, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [0] * 21, [0] * 21
    )
    fake.send(odo_bad)
    res = _pump(link, lambda r: bool(r.position) and link.stats.unsupported_frame > 0)
    pos = res.position[0]
    assert pos.source == "ODOMETRY" and pos.time_s == pytest.approx(2.0)
    np.testing.assert_allclose(pos.position_enu_m, [5.0, 4.0, 6.0])
    np.testing.assert_allclose(pos.velocity_enu_m_s, [1.0, 0.0, 0.0], atol=1e-7)
    assert link.stats.unsupported_frame == 1


def test_other_systems_and_components_are_ignored(link: AutopilotLink, fake: FakeAutopilot) -> None:
    intruder = fake.encoder(42, 1)
    camera = fake.encoder(1, 100)
    for mav in (intruder, camera):
        fake.send(fake.heartbeat(base_mode=157, custom_mode=px4_custom_mode(6)), mav)
        fake.send(mavlink2.MAVLink_local_position_ned_message(10, 9.0, 9.0, 9.0, 0, 0, 0), mav)
    fake.send(mavlink2.MAVLink_local_position_ned_message(20, 1.0, 0.0, 0.0, 0, 0, 0))  # the real autopilot
    res = _pump(link, lambda r: bool(r.position))
    assert res.status is None and link.status is None
    assert len(res.position) == 1 and res.position[0].position_enu_m[1] == 1.0
    assert link.stats.ignored_source == 4


def test_non_finite_telemetry_is_dropped(link: AutopilotLink, fake: FakeAutopilot) -> None:
    nan, inf = float("nan"), float("inf")
    fake.send(mavlink2.MAVLink_local_position_ned_message(10, nan, 0.0, 0.0, 0, 0, 0))
    fake.send(mavlink2.MAVLink_local_position_ned_message(11, 0.0, 0.0, 0.0, 0, inf, 0))
    fake.send(
        mavlink2.MAVLink_attitude_quaternion_message(12, 1.0, 0.0, 0.0, 0.0, 0.0, nan, 0.0, [0, 0, 0, 0])
    )
    fake.send(
        mavlink2.MAVLink_attitude_quaternion_message(13, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0, 0, 0, 0])
    )
    fake.send(mavlink2.MAVLink_highres_imu_message(14, nan, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    # Magnetometer/baro fields may be NaN: accepted.
    fake.send(
        mavlink2.MAVLink_highres_imu_message(15, 0, 0, -9.8, 0, 0, 0, nan, nan, nan, nan, nan, nan, nan, 0)
    )
    fake.send(mavlink2.MAVLink_local_position_ned_message(16, 1.0, 2.0, 3.0, 0, 0, 0))
    res = _pump(link, lambda r: bool(r.position) and bool(r.imu))
    assert link.stats.non_finite == 5
    assert [p.time_s for p in res.position] == [pytest.approx(0.016)]
    assert res.attitude == [] and len(res.imu) == 1
    for p in res.position:
        assert np.all(np.isfinite(p.position_enu_m)) and np.all(np.isfinite(p.velocity_enu_m_s))


def test_garbage_bytes_are_counted_not_fatal(link: AutopilotLink, fake: FakeAutopilot) -> None:
    rng = np.random.default_rng(1)
    for n in (1, 7, 64, 300, 2000):
        fake.send_raw(rng.bytes(n))
    good = mavlink2.MAVLink_local_position_ned_message(5, 1.0, 0.0, 0.0, 0, 0, 0).pack(fake.mav)
    corrupt = bytearray(good)
    corrupt[12] ^= 0xFF  # payload byte: CRC no longer matches
    fake.send_raw(bytes(corrupt))
    fake.send(mavlink2.MAVLink_local_position_ned_message(6, 1.0, 0.0, 0.0, 0, 0, 0))
    res = _pump(link, lambda r: bool(r.position))
    assert [p.time_s for p in res.position] == [pytest.approx(0.006)]
    assert link.stats.malformed >= 2


def test_a_datagram_ending_in_a_partial_frame_does_not_hold_back_the_queue(
    link: AutopilotLink, fake: FakeAutopilot
) -> None:
    # Found by fuzzing: pymavlink reads one UDP datagram per recv_msg() and answers None when it ends inside a
    # frame, which used to end the poll; one such datagram per tick would starve the autopilot's telemetry.
    fake.send_raw(bytes.fromhex("fd08000000010100"))  # a MAVLink 2 header cut short: "more to come"
    sent_ms = list(range(10, 16))
    for t_ms in sent_ms:
        fake.send(mavlink2.MAVLink_local_position_ned_message(t_ms, 1.0, 0.0, 0.0, 0, 0, 0))
    fd = link._conn.port.fileno()  # type: ignore[union-attr]
    assert select.select([fd], [], [], 2.0)[0], "nothing arrived on loopback"
    res = link.poll()  # one tick's poll: everything already queued must be read
    got_ms = [round(p.time_s * 1000) for p in res.position]
    # The cut header swallows the start of the next datagram (a byte stream parser cannot know better).
    assert set(got_ms) <= set(sent_ms) and len(got_ms) >= len(sent_ms) - 1, got_ms


def test_multi_chunk_statustext_is_reassembled(link: AutopilotLink, fake: FakeAutopilot) -> None:
    text = "A" * 50 + "B" * 50 + "tail"
    for seq, i in enumerate(range(0, len(text), 50)):
        fake.send(mavlink2.MAVLink_statustext_message(4, text[i : i + 50].encode(), 7, seq))
    res = _pump(link, lambda r: bool(r.status_texts))
    assert res.status_texts[0].text == text and res.status_texts[0].severity == 4


def test_statustext_reassembly_is_bounded() -> None:
    # A peer streaming full-length chunks that never close a text: bounded in length, count and time.
    now = [100.0]
    lk = AutopilotLink("udpin:127.0.0.1:0", clock=lambda: now[0])
    addr = lk.local_address
    assert addr is not None
    fk = FakeAutopilot(addr[1])
    try:

        def send_and_poll(chunk: bytes, chunk_id: int, seq: int, dt_s: float) -> list[str]:
            received = lk.stats.received
            fk.send(mavlink2.MAVLink_statustext_message(6, chunk, chunk_id, seq))
            now[0] += dt_s
            res = _pump(lk, lambda r: lk.stats.received > received)
            assert lk.stats.received == received + 1
            return [t.text for t in res.status_texts]

        texts: list[str] = []
        for seq in range(300):  # 0.3 s in all: the 2 s expiry alone would not end it
            texts += send_and_poll(b"x" * 50, 9, seq % 256, 0.001)
        assert texts == ["x" * 50 * 256]
        for chunk_id in range(1, 41):
            send_and_poll(b"y" * 50, 1000 + chunk_id, 0, 0.0)
        assert len(lk._text_chunks) == 16
        # A text that keeps coming expires 2 s after its first chunk, not after its latest one.
        for _ in range(30):
            send_and_poll(b"z" * 50, 7, 0, 0.1)
        assert len(lk._text_chunks[7][1]) <= 20
    finally:
        fk.close()
        lk.close()


# -------------------------------------------------------------------------------------------- what we send


def test_own_heartbeat_is_mavlink2_from_component_191(link: AutopilotLink, fake: FakeAutopilot) -> None:
    fake.send(fake.heartbeat())  # PX4 speaks first; the link answers to that address
    hb = _fake_wait(fake, "HEARTBEAT", link=link)
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 191
    assert hb.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER and hb.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
    assert hb._raw[0] == mavlink2.PROTOCOL_MARKER_V2
    assert link.stats.heartbeats_sent >= 1


def test_setpoints_and_monitoring_messages(link: AutopilotLink, fake: FakeAutopilot) -> None:
    fake.send(fake.heartbeat())
    _fake_wait(fake, "HEARTBEAT", link=link)
    q = np.array([0.9, 0.1, -0.2, 0.3])
    q /= np.linalg.norm(q)
    assert link.send_attitude_target(q, 0.55)
    assert link.send_attitude_target(q, 1.7, body_yaw_rate_frd_rad_s=0.4)
    assert not link.send_attitude_target([math.nan, 0, 0, 0], 0.5)
    assert not link.send_attitude_target(q, math.inf)
    assert not link.send_attitude_target([0, 0, 0, 0], 0.5)
    latent = np.linspace(-1.0, 1.0, 50).astype(np.float32)
    assert link.send_debug_float_array(3, "latent", latent)
    assert link.send_named_value_float("tick_ms", 1.25)
    assert link.send_statustext(mavlink2.MAV_SEVERITY_WARNING, "brake: stale lidar")
    long_text = "x" * 120
    assert link.send_statustext(mavlink2.MAV_SEVERITY_INFO, long_text)
    with pytest.raises(ValueError, match="longer than 10"):
        link.send_named_value_float("much_too_long", 1.0)
    with pytest.raises(ValueError, match="at most 58"):
        link.send_debug_float_array(1, "x", np.zeros(59))

    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and len([m for m in fake.received if m.get_type() == "STATUSTEXT"]) < 4:
        fake.drain()
        time.sleep(0.002)
    by_type: dict[str, list[Any]] = {}
    for m in fake.received:
        by_type.setdefault(m.get_type(), []).append(m)

    sp = by_type["SET_ATTITUDE_TARGET"]
    assert len(sp) == 2 and link.stats.rejected_setpoints == 3
    assert (sp[0].target_system, sp[0].target_component) == (1, 1)
    np.testing.assert_allclose(sp[0].q, q, atol=1e-7)
    assert sp[0].type_mask == 7 and sp[0].thrust == pytest.approx(0.55)
    assert sp[1].type_mask == 3 and sp[1].body_yaw_rate == pytest.approx(0.4) and sp[1].thrust == 1.0
    assert link.stats.thrust_clipped == 1

    dfa = by_type["DEBUG_FLOAT_ARRAY"][0]
    assert dfa.array_id == 3 and dfa.name == "latent" and dfa.get_srcComponent() == 191
    np.testing.assert_array_equal(np.asarray(dfa.data[:50], dtype=np.float32), latent)
    assert list(dfa.data[50:]) == [0.0] * 8

    nvf = by_type["NAMED_VALUE_FLOAT"][0]
    assert nvf.name == "tick_ms" and nvf.value == pytest.approx(1.25)

    texts = by_type["STATUSTEXT"]
    assert texts[0].text == "brake: stale lidar" and texts[0].id == 0
    chunks = texts[1:]
    assert {c.id for c in chunks} == {chunks[0].id} and chunks[0].id != 0
    assert [c.chunk_seq for c in chunks] == [0, 1, 2]
    assert "".join(c.text for c in chunks) == long_text


# -------------------------------------------------------------------------------------------- commands


def _ack(
    fake: FakeAutopilot, command: int, result: int, target: tuple[int, int] = (1, 191), **kw: Any
) -> None:
    fake.send(
        mavlink2.MAVLink_command_ack_message(command, result, kw.get("progress", 0), 0, target[0], target[1]),
        kw.get("mav"),
    )


def test_command_ack_retry_and_timeout_with_a_fake_clock(fake: FakeAutopilot) -> None:
    now = [100.0]
    lk = AutopilotLink("udpin:127.0.0.1:0", clock=lambda: now[0])
    try:
        addr = lk.local_address
        assert addr is not None
        fake.dest = ("127.0.0.1", addr[1])
        fake.send(fake.heartbeat())
        _pump(lk, lambda r: r.status is not None)

        arm = lk.arm()
        first = _fake_wait(fake, "COMMAND_LONG")
        assert first.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and first.param1 == 1.0
        assert first.confirmation == 0 and (first.target_system, first.target_component) == (1, 1)
        # Unanswered for 0.5 s: sent again with confirmation 1.
        now[0] += 0.51
        lk.poll()
        retry = _fake_wait(fake, "COMMAND_LONG")
        assert retry.confirmation == 1 and arm.attempts == 2 and lk.stats.command_retries == 1
        # ACKs for someone else, or from another system, do not answer it.
        _ack(fake, first.command, mavlink2.MAV_RESULT_ACCEPTED, target=(1, 190))
        _ack(fake, first.command, mavlink2.MAV_RESULT_ACCEPTED, mav=fake.encoder(42, 1))
        _pump(lk, lambda r: lk.stats.not_for_us >= 1 and lk.stats.ignored_source >= 1)
        assert arm.state is CommandState.PENDING
        _ack(fake, first.command, mavlink2.MAV_RESULT_ACCEPTED)
        res = _pump(lk, lambda r: bool(r.command_results))
        assert res.command_results == [arm] and arm.accepted and arm.state is CommandState.ACKED

        # A command nobody answers: three sends 0.5 s apart, then TIMED_OUT.
        land = lk.land()
        for _ in range(3):
            now[0] += 0.51
            res = lk.poll()
        assert land.state is CommandState.TIMED_OUT and land.attempts == 3 and res.command_results == [land]
        assert lk.stats.command_timeouts == 1
        sent = [m for m in fake.drain() if m.get_type() == "COMMAND_LONG"]
        assert [m.command for m in sent] == [mavlink2.MAV_CMD_NAV_LAND] * 3
        assert all(math.isnan(m.param4) for m in sent)

        # IN_PROGRESS extends the wait without resending.
        takeoff = lk.takeoff()
        _fake_wait(fake, "COMMAND_LONG")
        now[0] += 0.4
        _ack(fake, mavlink2.MAV_CMD_NAV_TAKEOFF, mavlink2.MAV_RESULT_IN_PROGRESS, progress=50)
        _pump(lk, lambda r: takeoff.progress == 50)
        now[0] += 0.4  # 0.8 s after the send, 0.4 s after the progress report
        lk.poll()
        assert takeoff.attempts == 1 and takeoff.state is CommandState.PENDING
        _ack(fake, mavlink2.MAV_CMD_NAV_TAKEOFF, mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)
        _pump(lk, lambda r: takeoff.done)
        assert takeoff.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED and not takeoff.accepted
    finally:
        lk.close()


def _responder(fake: FakeAutopilot, stop: threading.Event, skip_first: bool) -> None:
    seen = 0
    deadline = time.monotonic() + 5.0
    while not stop.is_set() and time.monotonic() < deadline:
        for m in fake.drain():
            if m.get_type() != "COMMAND_LONG":
                continue
            seen += 1
            if skip_first and m.confirmation == 0:
                continue
            _ack(fake, m.command, mavlink2.MAV_RESULT_ACCEPTED)
        time.sleep(0.002)


def test_blocking_set_mode_with_a_lost_first_try(link: AutopilotLink, fake: FakeAutopilot) -> None:
    fake.send(fake.heartbeat(base_mode=157))  # armed
    assert link.wait_for_heartbeat(2.0) is not None
    stop = threading.Event()
    thread = threading.Thread(target=_responder, args=(fake, stop, True), daemon=True)
    thread.start()
    try:
        t0 = time.monotonic()
        handle = link.wait(link.set_mode_name("OFFBOARD"))
        elapsed = time.monotonic() - t0
    finally:
        stop.set()
        thread.join(2.0)
    assert handle.accepted and handle.attempts == 2
    assert 0.45 < elapsed < 1.5  # one 0.5 s timeout, then the answer to the retry
    mode_cmds = [m for m in fake.received if m.get_type() == "COMMAND_LONG"]
    m = mode_cmds[-1]
    # PX4 encoding: param1 flags (custom mode enabled | armed, as MAVSDK sends it), param2 main, param3 sub.
    assert m.command == mavlink2.MAV_CMD_DO_SET_MODE
    assert (m.param1, m.param2, m.param3) == (129.0, 6.0, 0.0)
    # What the blocking helpers read is kept for the next poll.
    assert link.poll().status is not None


def test_hold_and_superseded_commands(link: AutopilotLink, fake: FakeAutopilot) -> None:
    fake.send(fake.heartbeat())
    link.wait_for_heartbeat(2.0)
    first = link.hold()
    second = link.set_mode(*PX4_MODES["AUTO.LOITER"])
    assert first.state is CommandState.SUPERSEDED and link.stats.commands_superseded == 1
    assert first in link.poll().command_results
    cmd = _fake_wait(fake, "COMMAND_LONG")
    assert (cmd.param1, cmd.param2, cmd.param3) == (1.0, 4.0, 3.0)
    _ack(fake, cmd.command, mavlink2.MAV_RESULT_ACCEPTED)
    _pump(link, lambda r: second.done)
    assert second.accepted


def test_incoming_commands_from_allowed_ground_stations(link: AutopilotLink, fake: FakeAutopilot) -> None:
    gcs = fake.encoder(255, 190)
    stranger = fake.encoder(42, 190)
    cmd = mavlink2.MAVLink_command_long_message(1, 191, mavlink2.MAV_CMD_USER_1, 0, 1, 2, 3, 4, 5, 6, 7)
    fake.send(cmd, gcs)
    fake.send(cmd, stranger)
    fake.send(
        mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_USER_1, 0, 0, 0, 0, 0, 0, 0, 0), gcs
    )
    res = _pump(link, lambda r: bool(r.incoming_commands) and link.stats.not_for_us > 0)
    assert len(res.incoming_commands) == 1
    inc = res.incoming_commands[0]
    assert (inc.command, inc.source_system, inc.source_component) == (mavlink2.MAV_CMD_USER_1, 255, 190)
    assert inc.params == (1, 2, 3, 4, 5, 6, 7)
    assert link.stats.ignored_source == 1
    assert link.send_command_ack(inc, mavlink2.MAV_RESULT_UNSUPPORTED)
    ack = _fake_wait(fake, "COMMAND_ACK", link=link)
    assert (ack.target_system, ack.target_component, ack.result) == (
        255,
        190,
        mavlink2.MAV_RESULT_UNSUPPORTED,
    )


def test_mode_names() -> None:
    assert px4_mode_name(50593792) == "AUTO.LOITER"
    assert px4_mode_name(393216) == "OFFBOARD"
    assert px4_mode_name(196608) == "POSCTL"
    assert px4_mode_name(100925440) == "AUTO.LAND"
    assert px4_mode_name(px4_custom_mode(4, 7)) == "UNKNOWN(4.7)"
    assert px4_mode_name(px4_custom_mode(42)) == "UNKNOWN(42.0)"
    for name, (main, sub) in PX4_MODES.items():
        assert px4_mode_name(px4_custom_mode(main, sub)) == name
    assert px4_custom_mode(4, 3) == 0x03040000


# -------------------------------------------------------------------------------------------- signing


def _key_file(tmp_path: Path, content: bytes, mode: int = 0o600) -> Path:
    path = tmp_path / "mavlink.key"
    path.write_bytes(content)
    os.chmod(path, mode)
    return path


def test_signing_key_file_checks(tmp_path: Path) -> None:
    assert load_signing_key(_key_file(tmp_path, _KEY)) == _KEY
    assert load_signing_key(_key_file(tmp_path, _KEY.hex().encode() + b"\n")) == _KEY
    with pytest.raises(PermissionError, match="chmod 600") as exc:
        load_signing_key(_key_file(tmp_path, _KEY, 0o644))
    assert _KEY.hex() not in str(exc.value)
    with pytest.raises(ValueError, match="32 raw bytes") as exc2:
        load_signing_key(_key_file(tmp_path, b"secret-passphrase"))
    assert "secret" not in str(exc2.value).replace(str(tmp_path), "")
    with pytest.raises(FileNotFoundError):
        load_signing_key(tmp_path / "missing.key")


def test_signed_link_rejects_unsigned_messages(tmp_path: Path) -> None:
    lk = AutopilotLink("udpin:127.0.0.1:0", signing_key_path=_key_file(tmp_path, _KEY))
    addr = lk.local_address
    assert addr is not None and lk.signing_enabled
    fk = FakeAutopilot(addr[1], key=_KEY)
    try:
        unsigned = fk.encoder(1, 1, sign=False)
        fk.send(mavlink2.MAVLink_local_position_ned_message(5, 9.0, 9.0, 9.0, 0, 0, 0), unsigned)
        wrong_key = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        wrong_key.signing.secret_key = bytes(32)
        wrong_key.signing.sign_outgoing = True
        wrong_key.signing.timestamp = fk.mav.signing.timestamp
        fk.send(mavlink2.MAVLink_local_position_ned_message(6, 9.0, 9.0, 9.0, 0, 0, 0), wrong_key)
        fk.send(fk.heartbeat())
        fk.send(mavlink2.MAVLink_local_position_ned_message(7, 1.0, 2.0, 3.0, 0, 0, 0))
        res = _pump(lk, lambda r: bool(r.position) and r.status is not None)
        assert [p.time_s for p in res.position] == [pytest.approx(0.007)]
        assert lk.stats.bad_signature == 2
        # Our heartbeat is signed (incompat flag 1) with the shared key: the fake (which rejects unsigned
        # messages) accepts it.
        hb = _fake_wait(fk, "HEARTBEAT", link=lk)
        assert hb._raw[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    finally:
        fk.close()
        lk.close()


# -------------------------------------------------------------------------------------- goals in flight


def test_mission_messages_for_this_component_from_allowed_senders(
    link: AutopilotLink, fake: FakeAutopilot
) -> None:
    gcs = fake.encoder(255, 190)
    stranger = fake.encoder(42, 190)
    count = mavlink2.MAVLink_mission_count_message(1, 191, 2, mavlink2.MAV_MISSION_TYPE_MISSION)
    fake.send(count, gcs)
    fake.send(count, stranger)  # not an allowed ground station
    # For the autopilot, or broadcast to every component: the autopilot's mission, not ours to answer.
    fake.send(mavlink2.MAVLink_mission_count_message(1, 1, 2, 0), gcs)
    fake.send(mavlink2.MAVLink_mission_request_list_message(1, 0, 0), gcs)
    fake.send(mavlink2.MAVLink_mission_clear_all_message(1, 191, 0), fake.mav)  # the autopilot may talk to us
    res = _pump(link, lambda r: len(r.mission_messages) >= 2 and link.stats.not_for_us >= 2)
    got = [(m.msg.get_type(), m.source_system, m.source_component) for m in res.mission_messages]
    assert got == [("MISSION_COUNT", 255, 190), ("MISSION_CLEAR_ALL", 1, 1)]
    assert res.mission_messages[0].msg.count == 2
    assert link.stats.rejected_mission_messages == 1 and link.stats.ignored_source == 1
    assert link.stats.not_for_us == 2


def test_send_mission_message_is_addressed_as_built(link: AutopilotLink, fake: FakeAutopilot) -> None:
    fake.send(fake.heartbeat())
    assert link.wait_for_heartbeat(2.0) is not None
    assert link.send_mission_message(mavlink2.MAVLink_mission_request_int_message(255, 190, 3, 0))
    req = _fake_wait(fake, "MISSION_REQUEST_INT", link=link)
    assert (req.get_srcSystem(), req.get_srcComponent()) == (1, 191)
    assert (req.target_system, req.target_component, req.seq) == (255, 190, 3)


def test_command_int_carries_its_frame_and_the_origin_is_read(
    link: AutopilotLink, fake: FakeAutopilot
) -> None:
    gcs = fake.encoder(255, 190)
    fake.send(
        mavlink2.MAVLink_command_int_message(
            1,
            191,
            mavlink2.MAV_FRAME_LOCAL_NED,
            mavlink2.MAV_CMD_DO_REPOSITION,
            0,
            0,
            -1,
            0,
            0,
            math.nan,
            40000,
            -20000,
            -1.5,
        ),
        gcs,
    )
    fake.send(
        mavlink2.MAVLink_command_long_message(1, 191, mavlink2.MAV_CMD_DO_REPOSITION, 0, 0, 0, 0, 0, 1, 2, 3),
        gcs,
    )
    fake.send(mavlink2.MAVLink_gps_global_origin_message(473977420, 85455940, 488000, 0))
    fake.send(
        mavlink2.MAVLink_home_position_message(473977420, 85455940, 488500, 0, 0, -0.5, [1, 0, 0, 0], 0, 0, 0)
    )
    res = _pump(link, lambda r: len(r.incoming_commands) == 2 and link.home_alt_amsl_m is not None)
    by_type = {c.frame: c for c in res.incoming_commands}
    assert set(by_type) == {mavlink2.MAV_FRAME_LOCAL_NED, None}  # None: a COMMAND_LONG has no frame
    assert by_type[mavlink2.MAV_FRAME_LOCAL_NED].params[4:] == (40000.0, -20000.0, -1.5)
    assert link.global_origin is not None
    assert (link.global_origin.lat_deg, link.global_origin.lon_deg) == pytest.approx((47.397742, 8.545594))
    assert link.global_origin.alt_amsl_m == pytest.approx(488.0)
    assert link.home_alt_amsl_m == pytest.approx(488.5)
