"""The ground-station state model driven by scripted MAVLink messages at known (injected) times.

Messages are built with pymavlink's encoders for the sender's (system, component), packed and parsed back, so
the model sees exactly what it would see on the wire (source ids in the header, MAVLink 2 truncation).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from groundstation.px4 import px4_custom_mode, px4_mode_ids, px4_mode_name
from groundstation.state import GcsState


class Sender:
    """Encodes messages as (system, component) and returns them parsed, as a receiver gets them."""

    def __init__(self, sysid: int, compid: int) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True

    def __call__(self, name: str, *args: Any) -> Any:
        msg = getattr(self.mav, f"{name}_encode")(*args)
        (parsed,) = self.parser.parse_buffer(msg.pack(self.mav))
        return parsed


AP = Sender(1, 1)
OB = Sender(1, 191)
OTHER = Sender(2, 1)


def ap_heartbeat(custom_mode: int, armed: bool = False) -> Any:
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return AP("heartbeat", mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base, custom_mode, 4)


def ob_heartbeat() -> Any:
    return OB("heartbeat", mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 4)


def test_px4_mode_words_round_trip() -> None:
    # PX4: custom_mode = (main << 16) | (sub << 24); OFFBOARD is main 6, AUTO.LOITER is main 4 sub 3.
    assert px4_custom_mode("OFFBOARD") == 6 << 16
    assert px4_custom_mode("AUTO.LOITER") == (4 << 16) | (3 << 24)
    assert px4_mode_ids("auto.land") == (4, 6)
    for name in ("MANUAL", "POSCTL", "OFFBOARD", "AUTO.TAKEOFF", "AUTO.LOITER", "AUTO.LAND", "AUTO.RTL"):
        assert px4_mode_name(px4_custom_mode(name)) == name
    assert px4_mode_name(42 << 16) == "UNKNOWN(42.0)"
    with pytest.raises(ValueError, match="unknown PX4 mode"):
        px4_mode_ids("HOVER")


def test_heartbeat_ages_and_link_state_with_injected_clock() -> None:
    st = GcsState(link_timeout_s=3.0)
    assert not st.autopilot_connected(0.0) and math.isinf(st.autopilot.age_s(0.0))
    st.update(ap_heartbeat(px4_custom_mode("AUTO.LOITER")), now=10.0)
    st.update(ob_heartbeat(), now=10.5)
    assert st.autopilot.age_s(11.25) == pytest.approx(1.25)
    assert st.onboard.age_s(11.25) == pytest.approx(0.75)
    assert st.autopilot_connected(12.9) and st.onboard_connected(12.9)
    # Silence: after link_timeout_s without a heartbeat the link is lost; a new heartbeat restores it.
    assert not st.autopilot_connected(13.1) and st.onboard_connected(13.1)
    assert not st.onboard_connected(13.6)
    st.update(ap_heartbeat(px4_custom_mode("AUTO.LOITER")), now=14.0)
    assert st.autopilot_connected(14.0) and st.autopilot.heartbeats == 2
    assert st.onboard.mav_type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER


def test_mode_armed_and_landed_state_come_from_the_autopilot_only() -> None:
    st = GcsState()
    st.update(ap_heartbeat(px4_custom_mode("AUTO.LOITER")), now=0.0)
    assert st.mode == "AUTO.LOITER" and not st.armed
    st.update(ap_heartbeat(px4_custom_mode("OFFBOARD"), armed=True), now=1.0)
    assert st.mode == "OFFBOARD" and st.armed
    # The onboard computer's heartbeat (MAV_AUTOPILOT_INVALID, custom_mode 0) must not change the mode.
    st.update(ob_heartbeat(), now=1.1)
    assert st.mode == "OFFBOARD" and st.armed
    # Nor may another vehicle's.
    st.update(OTHER("heartbeat", 2, 12, 0, px4_custom_mode("AUTO.LAND"), 4), now=1.2)
    assert st.mode == "OFFBOARD" and st.ignored_messages == 1
    st.update(AP("extended_sys_state", 0, mavlink2.MAV_LANDED_STATE_IN_AIR), now=1.3)
    assert st.landed_state_name == "IN_AIR"


def test_position_attitude_and_battery_in_project_frames() -> None:
    st = GcsState()
    # NED (north 1, east 2, down -3) is ENU (east 2, north 1, up 3).
    st.update(AP("local_position_ned", 100, 1.0, 2.0, -3.0, 0.5, -0.25, -1.0), now=0.0)
    np.testing.assert_allclose(st.position_enu_m, [2.0, 1.0, 3.0])
    np.testing.assert_allclose(st.velocity_enu_m_s, [-0.25, 0.5, 1.0])
    assert st.altitude_m == pytest.approx(3.0)
    assert st.speed_m_s == pytest.approx(math.sqrt(0.25 + 0.0625 + 1.0))
    st.update(AP("attitude", 100, 0.1, -0.2, 1.5, 0, 0, 0), now=0.0)
    assert (st.roll_rad, st.pitch_rad, st.yaw_rad) == pytest.approx((0.1, -0.2, 1.5))
    st.update(AP("sys_status", 0, 0, 0, 250, 16200, 1234, 87, 0, 0, 0, 0, 0, 0), now=0.0)
    assert st.battery_voltage_v == pytest.approx(16.2)
    assert st.battery_current_a == pytest.approx(12.34)
    assert st.battery_remaining_pct == 87


def test_setpoint_rate_from_a_burst_at_known_times() -> None:
    st = GcsState(setpoint_window_s=1.0)
    q = [1.0, 0.0, 0.0, 0.0]

    def target(t: float) -> None:
        st.update(AP("attitude_target", int(t * 1000), 7, q, 0.0, 0.0, 0.0, 0.5), now=t)

    # 50 Hz for 2 s (t = 0.00 .. 1.98), then silence.
    for i in range(100):
        target(i * 0.02)
    assert st.setpoint_rate_hz(1.99) == pytest.approx(50.0)
    # Half a second after the burst only the last half second of it is in the window.
    assert st.setpoint_rate_hz(2.49) == pytest.approx(25.0, abs=1.0)
    assert st.setpoint_rate_hz(3.5) == 0.0
    # A 10 Hz stream from t = 10 s.
    for i in range(30):
        target(10.0 + i * 0.1)
    assert st.setpoint_rate_hz(12.95) == pytest.approx(10.0)
    # The onboard component's own ATTITUDE_TARGET (if it ever sent one) is not the autopilot's.
    st.update(OB("attitude_target", 0, 7, q, 0.0, 0.0, 0.0, 0.5), now=12.95)
    assert st.setpoint_rate_hz(12.95) == pytest.approx(10.0)


def test_onboard_health_goal_and_statustext() -> None:
    st = GcsState()
    for name, value in (("lidar_age", 0.05), ("dl_miss", 3.0), ("goal_idx", 2.0), ("goal_dist", 4.25)):
        st.update(OB("named_value_float", 1000, name.encode(), value), now=5.0)
    assert st.health_value("lidar_age") == pytest.approx(0.05)
    assert st.health_value("dl_miss") == 3.0
    assert st.goal_index == 2 and st.goal_distance_m == pytest.approx(4.25)
    assert st.health_age_s("lidar_age", 6.5) == pytest.approx(1.5)
    assert math.isnan(st.health_value("scans"))
    # A short STATUSTEXT, then a chunked one (MAVLink 2: 50-character chunks, a shorter last one).
    st.update(OB("statustext", 4, b"brake-and-hover: LIDAR_STALE", 0, 0), now=6.0)
    long_text = "phase enter_offboard: takeoff complete, streaming setpoints before the switch"
    chunks = [long_text[:50], long_text[50:]]
    for seq, chunk in enumerate(chunks):
        st.update(OB("statustext", 6, chunk.encode(), 7, seq), now=6.1 + seq * 0.01)
    st.update(AP("statustext", 6, b"Armed by external command", 0, 0), now=6.2)
    texts = [(s.component, s.severity, s.text) for s in st.statustexts]
    assert texts == [
        (191, 4, "brake-and-hover: LIDAR_STALE"),
        (191, 6, long_text),
        (1, 6, "Armed by external command"),
    ]
    assert st.statustext_count == 3


def test_statustext_reassembly_is_bounded() -> None:
    # A peer that streams full-length chunks without ever closing a text must not grow the station's memory.
    st = GcsState()
    for seq in range(300):
        st.update(OB("statustext", 6, b"x" * 50, 9, seq % 256), now=1.0 + seq * 0.001)
    assert st.statustext_count == 1 and len(st.statustexts[0].text) == 256 * 50
    assert all(len(parts) < 256 for _, parts in st._text_chunks.values())
    for chunk_id in range(1, 41):
        st.update(OB("statustext", 6, b"y" * 50, 1000 + chunk_id, 0), now=2.0)
    assert len(st._text_chunks) <= 16
    # The texts pushed out are shown as they stood, oldest first.
    assert st.statustext_count == 1 + 41 - 16 and st.statustexts[1].text == "x" * 50 * (300 - 256)


def test_latent_from_debug_float_array_with_age() -> None:
    st = GcsState(latent_size=50)
    z = np.linspace(-1.0, 1.0, 50, dtype=np.float32)
    # The runtime pads to 58 floats; the trailing zeros are truncated on the wire and padded back on parsing.
    st.update(OB("debug_float_array", 123, b"latent", 1, [*z.tolist(), *[0.0] * 8]), now=20.0)
    assert st.latent is not None and st.latent.shape == (50,)
    np.testing.assert_allclose(st.latent, z, rtol=1e-6)
    assert st.latent_age_s(20.3) == pytest.approx(0.3)
    # Another array id is not the latent; the autopilot's arrays neither.
    st.update(OB("debug_float_array", 124, b"other", 2, [9.0] * 58), now=21.0)
    st.update(AP("debug_float_array", 124, b"latent", 1, [9.0] * 58), now=21.0)
    assert st.latents_received == 1 and st.latent_time_s == 20.0


def test_default_clock_is_used_without_now() -> None:
    t = [100.0]
    st = GcsState(clock=lambda: t[0])
    st.update(ap_heartbeat(px4_custom_mode("AUTO.LOITER")))
    t[0] = 102.0
    assert st.autopilot.age_s(st.clock()) == pytest.approx(2.0)
    assert st.autopilot_connected()
