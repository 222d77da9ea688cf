"""The PX4 MAVLink presentation against real pymavlink clients over loopback UDP (OS-assigned ports)."""

from __future__ import annotations

import math
import os
import random
import socket
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from sim_bridge import frames
from sim_bridge.mavlink import MavlinkAutopilot, MavlinkConfig, load_signing_key
from sim_bridge.mavlink.autopilot import AUTOPILOT_CAPABILITIES, FLIGHT_SW_GIT_HASH
from sim_bridge.px4.battery import Battery
from sim_bridge.px4.commander import Commander, NavState
from sim_bridge.px4.params import Params
from sim_bridge.state import AttitudeSetpoint, BodyRateSetpoint, PositionSetpoint, Setpoint, VehicleState

pytestmark = pytest.mark.network

mavlink = mavutil.mavlink
DT_S = 0.002


class FakeSim:
    """The attributes MavlinkAutopilot reads from the Simulator, without physics."""

    def __init__(self) -> None:
        self.time_s = 0.0
        self.params = Params()
        self.battery = Battery()
        self.commander = Commander(self.params, self.battery)
        self.estimated_state = VehicleState(position_enu_m=np.array([1.0, 2.0, 0.0]))
        self.true_state = self.estimated_state
        self.attitude_target: AttitudeSetpoint | None = None
        self.collective_thrust_norm = 0.0
        self.motor_outputs = np.zeros(4)
        self.home_enu_m = np.array([1.0, 2.0, 0.0])
        self.submitted: list[Setpoint] = []

    @property
    def time_us(self) -> int:
        return round(self.time_s * 1e6)

    def submit_setpoint(self, setpoint: Setpoint) -> None:
        self.submitted.append(setpoint)
        self.commander.on_setpoint(setpoint, self.time_s)

    def step(self, dt_s: float) -> None:
        self.time_s += dt_s
        self.estimated_state.time_s = self.time_s
        self.commander.update(self.time_s, self.estimated_state, self.collective_thrust_norm)


def _client(sysid: int = 245, compid: int = 190) -> Any:
    conn = mavutil.mavlink_connection(
        "udpin:127.0.0.1:0", source_system=sysid, source_component=compid, dialect="common"
    )
    return conn


def _port(conn: Any) -> int:
    return int(conn.port.getsockname()[1])


class Harness:
    """A FakeSim + MavlinkAutopilot + one client per link, pumped in sim time."""

    def __init__(
        self, tmp_path: Path, onboard_key: bytes | None = None, gcs_key: bytes | None = None
    ) -> None:
        self.sim = FakeSim()
        self.onboard = _client()
        self.gcs = _client(sysid=255, compid=190)
        kwargs: dict[str, Any] = {}
        if onboard_key is not None:
            key_path = tmp_path / "onboard.key"
            key_path.write_bytes(onboard_key)
            key_path.chmod(0o600)
            kwargs["onboard_signing_key_path"] = key_path
        if gcs_key is not None:
            key_path = tmp_path / "gcs.key"
            key_path.write_text(gcs_key.hex())
            key_path.chmod(0o600)
            kwargs["gcs_signing_key_path"] = key_path
        self.ap = MavlinkAutopilot(
            self.sim,
            MavlinkConfig(
                onboard_bind_port=0,
                onboard_remote_port=_port(self.onboard),
                gcs_bind_port=0,
                gcs_remote_port=_port(self.gcs),
                **kwargs,
            ),
        )
        self.seen: dict[str, list[Any]] = {"onboard": [], "gcs": []}

    def close(self) -> None:
        self.ap.close()
        self.onboard.close()
        self.gcs.close()

    def _drain(self) -> None:
        for name, conn in (("onboard", self.onboard), ("gcs", self.gcs)):
            for _ in range(10_000):
                msg = conn.recv_match(blocking=False)
                if msg is None:
                    break
                self.seen[name].append(msg)

    def pump(
        self, duration_s: float = 0.05, until: Callable[[], bool] | None = None, max_wall_s: float = 5.0
    ) -> bool:
        """Advances sim time in 2 ms steps, servicing the autopilot and draining both clients."""
        wall_deadline = time.monotonic() + max_wall_s
        for _ in range(max(1, round(duration_s / DT_S))):
            self.sim.step(DT_S)
            self.ap.service()
            self._drain()
            if until is not None and until():
                return True
            if time.monotonic() > wall_deadline:
                break
        return until() if until is not None else True

    def of(self, link: str, msg_type: str) -> list[Any]:
        return [m for m in self.seen[link] if m.get_type() == msg_type]

    def clear(self) -> None:
        self.seen = {"onboard": [], "gcs": []}

    def wait_for(self, link: str, msg_type: str, pred: Callable[[Any], bool] = lambda m: True) -> Any:
        found: list[Any] = []

        def check() -> bool:
            found[:] = [m for m in self.of(link, msg_type) if pred(m)]
            return bool(found)

        assert self.pump(2.0, check), f"no {msg_type} on the {link} link"
        return found[0]

    def ap_address(self, link: str) -> tuple[str, int]:
        return (self.ap.onboard if link == "onboard" else self.ap.gcs).local_address  # type: ignore[union-attr]


@pytest.fixture
def h(tmp_path: Path) -> Iterator[Harness]:
    harness = Harness(tmp_path)
    yield harness
    harness.close()
    assert harness.ap.counters["handler_error"] == 0


def _hello(h: Harness, conn: Any) -> None:
    """Like a real client: send a heartbeat so the autopilot knows our address."""
    conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    h.pump(0.01)


def test_speaks_first_with_px4_heartbeat(h: Harness) -> None:
    # Nobody has talked to the autopilot: it must still send heartbeats to the remote ports.
    for link in ("onboard", "gcs"):
        hb = h.wait_for(link, "HEARTBEAT")
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert hb.base_mode == 29 and hb.custom_mode == 50593792
        assert hb.system_status == mavlink.MAV_STATE_STANDBY
        assert mavutil.mode_string_v10(hb) == "LOITER"
    # It came from the bound port.
    assert h.ap.counters["received"] == 0


def test_stream_rates_on_the_onboard_link(h: Harness) -> None:
    h.pump(2.0)
    counts = {
        t: len(h.of("onboard", t)) for t in ("ATTITUDE", "ATTITUDE_QUATERNION", "SYS_STATUS", "HEARTBEAT")
    }
    assert 190 <= counts["ATTITUDE"] <= 210
    assert 95 <= counts["ATTITUDE_QUATERNION"] <= 105
    assert 9 <= counts["SYS_STATUS"] <= 11
    assert 2 <= counts["HEARTBEAT"] <= 3
    assert len(h.of("gcs", "ATTITUDE")) < counts["ATTITUDE"]
    sys_status = h.of("onboard", "SYS_STATUS")[-1]
    for bits in (sys_status.onboard_control_sensors_present, sys_status.onboard_control_sensors_health):
        assert bits & 0x1 and bits & 0x2 and bits & 0x4 and bits & 0x20
        assert bits & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    assert sys_status.voltage_battery > 16000
    # Home and global position around the configured home.
    home = h.wait_for("onboard", "HOME_POSITION")
    assert home.latitude == round(47.397742e7) and home.longitude == round(8.545594e7)
    gpi = h.of("onboard", "GLOBAL_POSITION_INT")[-1]
    assert gpi.lat == home.latitude and gpi.relative_alt == 0
    lpn = h.of("onboard", "LOCAL_POSITION_NED")[-1]
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((2.0, 1.0, 0.0))  # ENU (1, 2, 0) in NED


def test_prearm_bit_cleared_when_arming_would_be_refused(h: Harness) -> None:
    h.sim.commander.set_mode(6, 0, h.sim.time_s)  # Offboard without a stream
    h.clear()
    status = h.wait_for("onboard", "SYS_STATUS")
    assert not status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK


def test_arm_ack_addressed_to_sender_and_idempotent(h: Harness) -> None:
    _hello(h, h.onboard)
    for _ in range(3):  # MAVSDK retransmits identical commands
        h.onboard.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    h.pump(0.05)
    acks = h.of("onboard", "COMMAND_ACK")
    assert len(acks) == 3
    for ack in acks:
        assert ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert (ack.target_system, ack.target_component) == (245, 190)
    assert h.sim.commander.armed
    hb = h.wait_for("onboard", "HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb.base_mode == 157 and hb.system_status == mavlink.MAV_STATE_ACTIVE
    assert mavutil.mode_string_v10(hb) == "LOITER"


def test_offboard_via_set_attitude_target_and_do_set_mode(h: Harness) -> None:
    _hello(h, h.onboard)
    # Offboard while armed without a stream: refused.
    h.onboard.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    h.onboard.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0)
    h.pump(0.02)
    acks = h.of("onboard", "COMMAND_ACK")
    assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
    texts = [m.text for m in h.of("onboard", "STATUSTEXT")]
    assert "Armed by external command" in texts
    assert any("no offboard signal" in t for t in texts)
    # MAVSDK's Attitude(roll=0, pitch=0, yaw=90 deg, thrust=0.6): mask 7, q from NED Euler angles.
    yaw_ned = math.pi / 2
    q_ned = [math.cos(yaw_ned / 2), 0.0, 0.0, math.sin(yaw_ned / 2)]
    h.onboard.mav.set_attitude_target_send(0, 1, 1, 7, q_ned, 0, 0, 0, 0.6)
    h.onboard.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0)
    assert h.pump(0.5, lambda: len(h.of("onboard", "COMMAND_ACK")) >= 3)  # the ACK crosses loopback UDP
    assert h.of("onboard", "COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_ACCEPTED
    assert h.sim.commander.nav_state is NavState.OFFBOARD
    sp = h.sim.submitted[-1]
    assert isinstance(sp, AttitudeSetpoint)
    assert sp.thrust_norm == pytest.approx(0.6)
    assert math.isnan(sp.yaw_rate_ff_rad_s)
    # Heading east (NED yaw 90 deg) is ENU yaw 0: the identity attitude.
    np.testing.assert_allclose(sp.quat_enu_flu, [1.0, 0.0, 0.0, 0.0], atol=1e-9)
    hb = h.wait_for("onboard", "HEARTBEAT", lambda m: m.custom_mode == 393216)
    assert hb.base_mode == 145
    assert mavutil.mode_string_v10(hb) == "OFFBOARD"


def test_body_rate_and_position_setpoints_converted(h: Harness) -> None:
    _hello(h, h.onboard)
    # Rates: roll 0.1, pitch 0.2, yaw ignored (mask 4 | 128); FRD -> FLU negates y and z.
    h.onboard.mav.set_attitude_target_send(0, 1, 1, 4 | 128, [0, 0, 0, 0], 0.1, 0.2, 0.3, 0.5)
    # MAVSDK position_ned mask 2552: north 1, east 2, down -3, yaw 0 (north).
    h.onboard.mav.set_position_target_local_ned_send(0, 1, 1, 1, 2552, 1, 2, -3, 0, 0, 0, 0, 0, 0, 0.0, 0)
    # Velocity body (BODY_NED, mask 1479): forward 1 m/s with the vehicle heading north.
    h.onboard.mav.set_position_target_local_ned_send(0, 1, 1, 8, 1479, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0.5)
    h.pump(0.02)
    rates, pos, vel = h.sim.submitted[-3:]
    assert isinstance(rates, BodyRateSetpoint)
    np.testing.assert_allclose(rates.rates_flu_rad_s[:2], [0.1, -0.2])
    assert math.isnan(rates.rates_flu_rad_s[2])
    assert isinstance(pos, PositionSetpoint)
    np.testing.assert_allclose(pos.position_enu_m, [2.0, 1.0, 3.0])
    assert np.all(np.isnan(pos.velocity_enu_m_s))
    assert pos.yaw_enu_rad == pytest.approx(math.pi / 2)
    assert isinstance(vel, PositionSetpoint)
    # The fake vehicle's identity ENU attitude heads east, so body-forward is east.
    np.testing.assert_allclose(vel.velocity_enu_m_s, [1.0, 0.0, 0.0], atol=1e-9)
    assert vel.yaw_rate_enu_rad_s == pytest.approx(-0.5)
    # Wrong target system: not for us, not proof of life.
    n = len(h.sim.submitted)
    h.onboard.mav.set_attitude_target_send(0, 7, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5)
    h.pump(0.01)
    assert len(h.sim.submitted) == n and h.ap.counters["not_for_us"] >= 1


def test_set_mode_message_converted_like_px4(h: Harness) -> None:
    _hello(h, h.onboard)
    h.onboard.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0x06040000)  # AUTO.LAND
    h.pump(0.02)
    assert h.sim.commander.nav_state is NavState.LAND
    assert h.of("onboard", "COMMAND_ACK")[-1].command == mavlink.MAV_CMD_DO_SET_MODE


def test_unknown_command_unsupported(h: Harness) -> None:
    _hello(h, h.onboard)
    for _ in range(2):
        h.onboard.mav.command_long_send(1, 1, 31010, 0, 0, 0, 0, 0, 0, 0, 0)
    h.pump(0.02)
    acks = h.of("onboard", "COMMAND_ACK")
    assert [a.result for a in acks] == [mavlink.MAV_RESULT_UNSUPPORTED] * 2
    assert h.ap.counters["unsupported_cmd"] == 2


def test_command_int_takeoff(h: Harness) -> None:
    _hello(h, h.onboard)
    h.onboard.mav.command_int_send(1, 1, 0, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, math.nan)
    assert h.pump(0.5, lambda: bool(h.of("onboard", "COMMAND_ACK")))  # the ACK crosses loopback UDP
    assert h.of("onboard", "COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_ACCEPTED
    assert h.sim.commander.nav_state is NavState.TAKEOFF


def test_param_protocol_bytewise_int32(h: Harness) -> None:
    _hello(h, h.onboard)
    params = h.sim.params
    h.onboard.mav.param_request_list_send(1, 1)
    assert h.pump(1.0, lambda: len(h.of("onboard", "PARAM_VALUE")) >= len(params))
    values = {m.param_id: m for m in h.of("onboard", "PARAM_VALUE")}
    assert len(values) == len(params)
    assert {m.param_count for m in values.values()} == {len(params)}
    assert sorted(m.param_index for m in values.values()) == list(range(len(params)))
    act = values["COM_OBL_RC_ACT"]
    assert act.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", act.param_value))[0] == 5  # bytewise, not 5.0
    assert values["MPC_THR_HOVER"].param_value == pytest.approx(0.5)
    # PARAM_SET with a bytewise INT32.
    h.clear()
    as_float = struct.unpack("<f", struct.pack("<i", 4))[0]
    h.onboard.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", as_float, mavlink.MAV_PARAM_TYPE_INT32)
    reply = h.wait_for("onboard", "PARAM_VALUE")
    assert struct.unpack("<i", struct.pack("<f", reply.param_value))[0] == 4
    assert params["COM_OBL_RC_ACT"] == 4
    # Out of range: the unchanged value comes back.
    h.clear()
    h.onboard.mav.param_set_send(1, 1, b"MPC_THR_HOVER", 5.0, mavlink.MAV_PARAM_TYPE_REAL32)
    reply = h.wait_for("onboard", "PARAM_VALUE")
    assert reply.param_id == "MPC_THR_HOVER" and reply.param_value == pytest.approx(0.5)
    assert h.ap.counters["param_rejected"] == 1
    # Read by index and by name.
    h.clear()
    h.onboard.mav.param_request_read_send(1, 1, b"", params.index("MIS_TAKEOFF_ALT"))
    h.onboard.mav.param_request_read_send(1, 1, b"MPC_LAND_SPEED", -1)
    h.pump(0.02)
    assert [m.param_id for m in h.of("onboard", "PARAM_VALUE")] == ["MIS_TAKEOFF_ALT", "MPC_LAND_SPEED"]


def test_request_message_autopilot_version_and_home(h: Harness) -> None:
    _hello(h, h.onboard)
    h.onboard.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
    version = h.wait_for("onboard", "AUTOPILOT_VERSION")
    assert version.capabilities == AUTOPILOT_CAPABILITIES
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert not version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_FTP
    assert version.flight_sw_version >> 24 == 1
    h.clear()
    h.onboard.mav.command_long_send(
        1, 1, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0
    )
    h.onboard.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0)
    h.pump(0.02)
    assert h.of("onboard", "AUTOPILOT_VERSION") and h.of("onboard", "HOME_POSITION")
    assert all(a.result == mavlink.MAV_RESULT_ACCEPTED for a in h.of("onboard", "COMMAND_ACK"))


def test_autopilot_version_custom_versions_use_px4_layout(h: Harness) -> None:
    # PX4: bytes 0-2 = vendor version (patch, minor, major), bytes 3-7 = top 5 bytes of the git hash as a
    # little-endian uint64. MAVSDK's info plugin decodes it this way (vendor 0.0.0, hash from the top byte).
    _hello(h, h.onboard)
    h.onboard.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
    version = h.wait_for("onboard", "AUTOPILOT_VERSION")
    custom = bytes(version.flight_custom_version)
    assert custom[:3] == b"\x00\x00\x00"
    assert custom[3:][::-1].hex() == FLIGHT_SW_GIT_HASH
    assert bytes(version.middleware_custom_version)[3:] == custom[3:]


def test_flight_information_on_request_and_as_stream(h: Harness) -> None:
    _hello(h, h.onboard)
    h.onboard.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 264, 0, 0, 0, 0, 0, 0)
    info = h.wait_for("onboard", "FLIGHT_INFORMATION")
    assert (info.arming_time_utc, info.takeoff_time_utc) == (0, 0)  # disarmed
    assert h.of("onboard", "COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_ACCEPTED
    assert h.sim.commander.arm(h.sim.time_s).accepted
    armed_at_us = h.sim.time_us
    h.pump(0.5)
    h.clear()
    # MAVSDK's subscribe_flight_information asks for it at 1 Hz; the legacy command is answered too.
    h.onboard.mav.command_long_send(
        1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 264, 1_000_000, 0, 0, 0, 0, 0
    )
    h.onboard.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_FLIGHT_INFORMATION, 0, 1, 0, 0, 0, 0, 0, 0)
    h.pump(1.1)
    assert [a.result for a in h.of("onboard", "COMMAND_ACK")] == [mavlink.MAV_RESULT_ACCEPTED] * 2
    infos = h.of("onboard", "FLIGHT_INFORMATION")
    assert len(infos) >= 2
    # PX4 fills the *_utc fields with microseconds since boot; not airborne yet, so no takeoff time.
    assert infos[-1].arming_time_utc == armed_at_us and infos[-1].takeoff_time_utc == 0
    assert infos[-1].time_boot_ms > armed_at_us // 1000


def test_altitude_and_scaled_pressure_streams(h: Harness) -> None:
    h.sim.estimated_state.position_enu_m = np.array([1.0, 2.0, 3.0])  # 3 m above home
    alt = h.wait_for("onboard", "ALTITUDE")
    assert alt.altitude_relative == pytest.approx(3.0) and alt.altitude_local == pytest.approx(3.0)
    assert alt.altitude_amsl == pytest.approx(488.0 + 3.0) and alt.altitude_monotonic == alt.altitude_amsl
    assert math.isnan(alt.bottom_clearance)
    pressure = h.wait_for("onboard", "SCALED_PRESSURE")
    assert 940.0 < pressure.press_abs < 960.0  # ISA at ~490 m AMSL
    imu = h.wait_for("onboard", "HIGHRES_IMU")
    assert pressure.press_abs == pytest.approx(imu.abs_pressure, abs=0.01)


def test_ping_timesync_and_mission_count(h: Harness) -> None:
    _hello(h, h.onboard)
    h.onboard.mav.ping_send(123456, 42, 0, 0)
    h.onboard.mav.timesync_send(0, 777)
    h.onboard.mav.mission_request_list_send(1, 1, mavlink.MAV_MISSION_TYPE_FENCE)
    h.pump(0.02)
    ping = next(p for p in h.of("onboard", "PING") if p.seq == 42)
    assert (ping.time_usec, ping.target_system, ping.target_component) == (123456, 245, 190)
    sync = next(t for t in h.of("onboard", "TIMESYNC") if t.ts1 == 777)
    assert 0 < sync.tc1 <= h.sim.time_us * 1000  # the autopilot's own boot time, ns
    count = h.of("onboard", "MISSION_COUNT")[0]
    assert count.count == 0 and count.mission_type == mavlink.MAV_MISSION_TYPE_FENCE
    assert (count.target_system, count.target_component) == (245, 190)


def test_set_message_interval_changes_rate(h: Harness) -> None:
    _hello(h, h.onboard)
    h.onboard.mav.command_long_send(
        1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mavlink.MAVLINK_MSG_ID_ATTITUDE, 100_000, 0, 0, 0, 0, 0
    )
    h.onboard.mav.command_long_send(
        1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, -1, 0, 0, 0, 0, 0
    )
    h.pump(0.01)
    assert [a.result for a in h.of("onboard", "COMMAND_ACK")] == [mavlink.MAV_RESULT_ACCEPTED] * 2
    h.clear()
    h.pump(1.0)
    assert 9 <= len(h.of("onboard", "ATTITUDE")) <= 11
    assert not h.of("onboard", "HIGHRES_IMU")
    assert h.ap.stream_rate_hz(h.ap.onboard, "ATTITUDE") == pytest.approx(10.0)
    # 0 restores the default.
    h.onboard.mav.command_long_send(
        1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0
    )
    h.pump(0.01)
    assert h.ap.stream_rate_hz(h.ap.onboard, "ATTITUDE") == pytest.approx(100.0)


def test_forwarding_between_onboard_computer_and_gcs(h: Harness) -> None:
    companion = _client(sysid=1, compid=191)
    try:
        # The companion talks to the autopilot's onboard port (as the onboard runtime does).
        dest = h.ap_address("onboard")
        buf = companion.mav.named_value_float_encode(123, b"tick_ms", 4.5).pack(companion.mav)
        companion.port.sendto(buf, dest)
        msg = h.wait_for("gcs", "NAMED_VALUE_FLOAT")
        assert msg.get_srcComponent() == 191 and msg.name == "tick_ms" and msg.value == pytest.approx(4.5)
        assert h.ap.counters["forwarded"] >= 1
        # A GCS command addressed to component 191 goes to the onboard link (to the latest peer there).
        _hello(h, h.gcs)
        h.gcs.mav.command_long_send(1, 191, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0)
        got: list[Any] = []

        def companion_got_it() -> bool:
            m = companion.recv_match(type="COMMAND_LONG", blocking=False)
            if m is not None:
                got.append(m)
            return bool(got)

        assert h.pump(1.0, companion_got_it)
        assert got[0].target_component == 191
        # ... and is not acknowledged by the autopilot itself.
        assert not h.of("gcs", "COMMAND_ACK")
    finally:
        companion.close()


def test_garbage_and_truncated_frames_are_counted_and_survived(h: Harness) -> None:
    rng = random.Random(1234)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        good = h.onboard.mav.ping_encode(1, 99, 0, 0).pack(h.onboard.mav)
        for link in ("onboard", "gcs"):
            dest = h.ap_address(link)
            for _ in range(50):
                raw.sendto(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))), dest)
            for cut in range(1, len(good)):
                raw.sendto(good[:cut], dest)  # truncated frames
            garbled = bytearray(good)
            garbled[12] ^= 0xFF  # bad CRC
            raw.sendto(bytes(garbled), dest)
            raw.sendto(b"\xfd" + b"\xff" * 40, dest)  # plausible magic, nonsense header
            h.pump(0.05)
        assert h.ap.counters["malformed"] >= 100
        assert h.ap.counters["handler_error"] == 0
        # Still answering, on both links.
        _hello(h, h.onboard)
        h.onboard.mav.ping_send(5, 77, 0, 0)
        assert h.wait_for("onboard", "PING", lambda m: m.seq == 77)
        _hello(h, h.gcs)
        h.gcs.mav.ping_send(5, 78, 0, 0)
        assert h.wait_for("gcs", "PING", lambda m: m.seq == 78)
    finally:
        raw.close()


KEY = bytes(range(32))
OTHER_KEY = bytes(range(100, 132))


@pytest.fixture
def signed(tmp_path: Path) -> Iterator[Harness]:
    harness = Harness(tmp_path, onboard_key=KEY, gcs_key=KEY)
    yield harness
    harness.close()
    assert harness.ap.counters["handler_error"] == 0


def _arm_cmd(conn: Any) -> bytes:
    buf: bytes = conn.mav.command_long_encode(
        1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
    ).pack(conn.mav)
    conn.mav.seq = (conn.mav.seq + 1) % 256
    return buf


def test_signing_rejects_unsigned_and_wrong_key(signed: Harness) -> None:
    h = signed
    dest = h.ap_address("onboard")
    # Unsigned (MAVSDK-style) arm and setpoint: rejected and counted.
    h.onboard.port.sendto(_arm_cmd(h.onboard), dest)
    sat = h.onboard.mav.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5)
    h.onboard.port.sendto(sat.pack(h.onboard.mav), dest)
    h.pump(0.02)
    assert h.ap.counters["signature_rejected"] == 2
    assert not h.sim.commander.armed and not h.sim.submitted
    # Signed with the wrong key: rejected too.
    h.onboard.setup_signing(OTHER_KEY, sign_outgoing=True)
    h.onboard.port.sendto(_arm_cmd(h.onboard), dest)
    h.pump(0.02)
    assert h.ap.counters["signature_rejected"] == 3
    assert not h.sim.commander.armed
    assert not h.of("onboard", "COMMAND_ACK")


def test_signing_accepts_correctly_signed_and_rejects_replay(signed: Harness) -> None:
    h = signed
    dest = h.ap_address("onboard")
    h.onboard.setup_signing(KEY, sign_outgoing=True)
    sat = h.onboard.mav.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5)
    h.onboard.port.sendto(sat.pack(h.onboard.mav), dest)
    arm = _arm_cmd(h.onboard)
    h.onboard.port.sendto(arm, dest)
    h.pump(0.02)
    assert h.sim.commander.armed and len(h.sim.submitted) == 1
    ack = h.wait_for("onboard", "COMMAND_ACK")
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert ack._signed  # outgoing traffic on a keyed link is signed (pymavlink verified it)
    assert h.ap.counters["signature_rejected"] == 0
    # Disarm, then replay the captured arm frame: the old timestamp is refused.
    h.sim.commander.disarm(h.sim.time_s)
    h.onboard.port.sendto(arm, dest)
    h.pump(0.02)
    assert h.ap.counters["signature_rejected"] == 1
    assert not h.sim.commander.armed
    # Unsigned telemetry requests stay accepted (only commands/setpoints need a signature).
    h.onboard.disable_signing()
    h.onboard.mav.ping_send(1, 55, 0, 0)
    h.pump(0.02)
    assert any(p.seq == 55 for p in h.of("onboard", "PING"))


def test_signing_key_file_permissions(tmp_path: Path) -> None:
    path = tmp_path / "key"
    path.write_bytes(KEY)
    path.chmod(0o644)
    with pytest.raises(PermissionError):
        load_signing_key(path)
    path.chmod(0o600)
    assert load_signing_key(path) == KEY
    path.write_bytes(b"short")
    with pytest.raises(ValueError, match="32 raw bytes") as excinfo:
        load_signing_key(path)
    assert "short" not in str(excinfo.value)


def test_statustext_from_commander_events_on_both_links(h: Harness) -> None:
    h.sim.commander.set_mode(4, 6, h.sim.time_s)
    h.sim.commander.arm(h.sim.time_s)  # refused in Land: an event
    h.pump(0.02)
    for link in ("onboard", "gcs"):
        texts = [m.text for m in h.of(link, "STATUSTEXT")]
        assert any(t.startswith("Arming denied") for t in texts)


def test_attitude_telemetry_frames(h: Harness) -> None:
    # Yaw 30 deg left of east (ENU) is heading 60 deg (NED); rolled right 10 deg.
    yaw_enu, roll = math.radians(30.0), math.radians(10.0)
    q_yaw = np.array([math.cos(yaw_enu / 2), 0, 0, math.sin(yaw_enu / 2)])
    # Right wing down is a positive rotation about body x in FLU as in FRD (x is shared).
    q_roll = np.array([math.cos(roll / 2), math.sin(roll / 2), 0, 0])
    h.sim.estimated_state.quat_enu_flu = frames.quat_multiply(q_yaw, q_roll)
    h.sim.estimated_state.velocity_enu_m_s = np.array([0.0, 1.0, 0.5])  # north 1 m/s, climbing
    h.clear()
    att = h.wait_for("onboard", "ATTITUDE")
    assert att.yaw == pytest.approx(math.radians(60.0), abs=1e-5)
    assert att.roll == pytest.approx(roll, abs=1e-5)
    lpn = h.wait_for("onboard", "LOCAL_POSITION_NED")
    assert (lpn.vx, lpn.vy, lpn.vz) == pytest.approx((1.0, 0.0, -0.5))
    gpi = h.wait_for("onboard", "GLOBAL_POSITION_INT")
    assert gpi.hdg == 6000 and gpi.vx == 100 and gpi.vz == -50
    imu = h.wait_for("onboard", "HIGHRES_IMU")
    assert imu.zacc < -9.0  # at rest an FRD accelerometer reads -g on z


def test_real_simulator_end_to_end_takeoff_and_land(tmp_path: Path) -> None:
    """The real Simulator behind the MAVLink layer: arm, take off, land and auto-disarm over UDP."""
    pytest.importorskip("mujoco")
    simulator = pytest.importorskip("sim_bridge.simulator")
    sim = simulator.Simulator(simulator.SimConfig(lidar=None))
    sim.reset("empty", seed=0)
    client = _client()
    ap = MavlinkAutopilot(
        sim, MavlinkConfig(onboard_bind_port=0, onboard_remote_port=_port(client), gcs_enabled=False)
    )
    landed_states: list[int] = []
    try:

        def run(duration_s: float, until: Callable[[], bool] | None = None) -> None:
            for _ in range(round(duration_s / 0.004)):
                sim.step(duration_s=0.004)
                ap.service()
                for _ in range(1000):
                    m = client.recv_match(blocking=False)
                    if m is None:
                        break
                    if m.get_type() == "EXTENDED_SYS_STATE":
                        landed_states.append(m.landed_state)
                if until is not None and until():
                    return

        run(0.1)
        client.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        client.mav.command_long_send(1, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, math.nan, 0, 0, math.nan)
        client.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        run(8.0, lambda: sim.commander.nav_state is NavState.HOLD)
        assert sim.commander.nav_state is NavState.HOLD
        assert sim.true_state.position_enu_m[2] == pytest.approx(sim.params["MIS_TAKEOFF_ALT"], abs=0.4)
        client.mav.command_long_send(1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, math.nan, 0, 0, 0)
        run(12.0, lambda: not sim.commander.armed)
        assert not sim.commander.armed
        assert sim.commander.nav_state is NavState.HOLD
        assert mavlink.MAV_LANDED_STATE_TAKEOFF in landed_states
        assert mavlink.MAV_LANDED_STATE_LANDING in landed_states
        assert landed_states[-1] == mavlink.MAV_LANDED_STATE_ON_GROUND
        assert ap.counters["handler_error"] == 0
    finally:
        ap.close()
        client.close()
