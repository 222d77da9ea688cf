"""Fuzz harnesses of the MAVLink parsers: the simulator's autopilot (``sim_bridge.mavlink``, both links,
unsigned and signed), the onboard link (``onboard.io.autopilot_link``) and the ground station
(``groundstation.monitor`` + ``groundstation.state``), each with its structured datagram generator.
"""

from __future__ import annotations

import math
import os
import random
import tempfile
import traceback
from collections import Counter, deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

# The ground station sets this before importing mavutil; do the same so import order does not matter.
os.environ.setdefault("MAVLINK20", "1")

import numpy as np
from pymavlink.dialects.v20 import common as M

from benchmarks import fuzz_mavlink as fm
from benchmarks.fuzz_common import FuzzFailure, _finite, _parse_frames, _require

# ---------------------------------------------------------------------------------------------- sim_bridge

_GCS_SYSID, _GCS_COMPID = 255, 190


class _FakeSim:
    """The attributes MavlinkAutopilot reads from the Simulator, with the real commander and parameters."""

    def __init__(self) -> None:
        from sim_bridge.px4.battery import Battery
        from sim_bridge.px4.commander import Commander
        from sim_bridge.px4.params import Params
        from sim_bridge.state import VehicleState

        self.time_s = 0.0
        self.params = Params()
        self.battery = Battery()
        self.commander = Commander(self.params, self.battery)
        self.estimated_state = VehicleState(position_enu_m=np.array([1.0, 2.0, 0.0]))
        self.true_state = self.estimated_state
        self.attitude_target: Any = None
        self.collective_thrust_norm = 0.0
        self.motor_outputs = np.zeros(4)
        self.home_enu_m = np.array([1.0, 2.0, 0.0])
        self.submitted: list[Any] = []

    @property
    def time_us(self) -> int:
        return round(self.time_s * 1e6)

    def submit_setpoint(self, setpoint: Any) -> None:
        self.submitted.append(setpoint)
        self.commander.on_setpoint(setpoint, self.time_s)

    def step(self, dt_s: float) -> None:
        self.time_s += dt_s
        self.estimated_state.time_s = self.time_s
        self.commander.update(self.time_s, self.estimated_state, self.collective_thrust_norm)


def _sim_bridge_param_names() -> list[str]:
    from sim_bridge.px4.params import SPECS

    return [*SPECS, "_HASH_CHECK"]


_SIM_MSG_IDS = (
    M.MAVLINK_MSG_ID_COMMAND_LONG,
    M.MAVLINK_MSG_ID_COMMAND_INT,
    M.MAVLINK_MSG_ID_SET_MODE,
    M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
    M.MAVLINK_MSG_ID_PARAM_SET,
    M.MAVLINK_MSG_ID_PING,
    M.MAVLINK_MSG_ID_TIMESYNC,
    M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
    M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
    M.MAVLINK_MSG_ID_MISSION_COUNT,
    M.MAVLINK_MSG_ID_HEARTBEAT,
    M.MAVLINK_MSG_ID_STATUSTEXT,
)
_TARGET_PINS = {"target_system": [0, 1], "target_component": [0, 1]}
_SIM_PINS: dict[int, dict[str, Any]] = {
    M.MAVLINK_MSG_ID_COMMAND_LONG: {
        **_TARGET_PINS,
        "command": [400, 176, 22, 21, 20, 511, 510, 512, 520, 410, 528, 16, 0xFFFF],
    },
    M.MAVLINK_MSG_ID_COMMAND_INT: {
        **_TARGET_PINS,
        "command": [400, 176, 22, 21, 20, 511, 512],
        "frame": [0, 1, 3, 6, 11],
    },
    M.MAVLINK_MSG_ID_SET_MODE: {"target_system": [0, 1]},
    M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: _TARGET_PINS,
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: {**_TARGET_PINS, "coordinate_frame": [1, 8, 7, 0]},
    M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: _TARGET_PINS,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: {**_TARGET_PINS, "param_index": [-1, 0, 5, 32767]},
    M.MAVLINK_MSG_ID_PARAM_SET: {**_TARGET_PINS, "param_type": [9, 6, 5, 0, 255]},
    M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: _TARGET_PINS,
    M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: _TARGET_PINS,
    M.MAVLINK_MSG_ID_MISSION_COUNT: _TARGET_PINS,
}


def _check_setpoint(sp: Any) -> None:
    """A setpoint the autopilot accepted must be one its controllers can fly (no inf, unit quaternion)."""
    from sim_bridge.state import AttitudeSetpoint, BodyRateSetpoint, PositionSetpoint

    if isinstance(sp, AttitudeSetpoint):
        q = np.asarray(sp.quat_enu_flu, dtype=np.float64)
        _require(q.shape == (4,) and bool(np.all(np.isfinite(q))), f"attitude setpoint quaternion {q}")
        _require(abs(float(np.linalg.norm(q)) - 1.0) < 1e-6, f"attitude setpoint not unit: {q}")
        _require(math.isfinite(sp.thrust_norm) and 0.0 <= sp.thrust_norm <= 1.0, f"thrust {sp.thrust_norm}")
        _require(not math.isinf(sp.yaw_rate_ff_rad_s), f"yaw rate {sp.yaw_rate_ff_rad_s}")
    elif isinstance(sp, BodyRateSetpoint):
        _require(not bool(np.any(np.isinf(sp.rates_flu_rad_s))), f"body rates {sp.rates_flu_rad_s}")
        _require(math.isfinite(sp.thrust_norm) and 0.0 <= sp.thrust_norm <= 1.0, f"thrust {sp.thrust_norm}")
    elif isinstance(sp, PositionSetpoint):
        values = np.concatenate(
            [
                sp.position_enu_m,
                sp.velocity_enu_m_s,
                sp.accel_enu_m_s2,
                [sp.yaw_enu_rad, sp.yaw_rate_enu_rad_s],
            ]
        )
        _require(not bool(np.any(np.isinf(values))), f"position setpoint {values}")
    else:
        raise FuzzFailure(f"unknown setpoint type {type(sp).__name__}")


class SimBridgeHarness:
    """``MavlinkAutopilot._handle_datagram``: the entry every datagram on either link goes through.

    Args:
        signing: give both links a signing key (then unsigned commands/setpoints must be refused).
    """

    def __init__(self, signing: bool = False) -> None:
        from sim_bridge.mavlink import MavlinkAutopilot, MavlinkConfig

        self.sim = _FakeSim()
        self._tmp = tempfile.TemporaryDirectory(prefix="fuzz_sim_")
        kwargs: dict[str, Any] = {}
        self.key: bytes | None = None
        if signing:
            self.key = bytes(range(32))
            key_path = Path(self._tmp.name) / "link.key"
            key_path.write_bytes(self.key)
            key_path.chmod(0o600)
            kwargs = {"onboard_signing_key_path": key_path, "gcs_signing_key_path": key_path}
        # Remote port 9 (discard) is never reached: sends are captured below.
        self.ap = MavlinkAutopilot(
            self.sim,
            MavlinkConfig(
                onboard_bind_port=0, onboard_remote_port=9, gcs_bind_port=0, gcs_remote_port=9, **kwargs
            ),
        )
        self.sent: dict[str, list[bytes]] = {link.name: [] for link in self.ap.links}
        for link in self.ap.links:
            link.send_raw = self._capture(link.name)  # type: ignore[method-assign]
        self.handler_errors: list[str] = []
        dispatch = self.ap._dispatch

        def recording_dispatch(link: Any, msg: Any) -> None:
            # _handle_datagram turns a handler exception into a counter; keep the traceback for the report.
            try:
                dispatch(link, msg)
            except Exception:
                self.handler_errors.append(traceback.format_exc())
                raise

        self.ap._dispatch = recording_dispatch  # type: ignore[method-assign]
        self._inputs = 0
        self._probe_ts = 0
        self._seen_setpoints = 0

    def _capture(self, name: str) -> Callable[..., bool]:
        def send_raw(buf: bytes | bytearray, destination: tuple[str, int] | None = None) -> bool:
            sent = self.sent[name]
            sent.append(bytes(buf))
            if len(sent) > 512:
                del sent[:-64]
            return True

        return send_raw

    def feed(self, data: bytes) -> None:
        """Handles one datagram, alternately on the onboard and the GCS link."""
        self._inputs += 1
        link = self.ap.links[self._inputs % len(self.ap.links)]
        self.sim.step(0.002)
        self.ap._handle_datagram(link, data, ("127.0.0.1", 47000))
        self.ap._send_events()
        _require(
            not self.handler_errors,
            f"handler raised:\n{self.handler_errors[-1] if self.handler_errors else ''}",
        )
        _require(self.ap.counters["handler_error"] == 0, "handler_error counter went up")
        for sp in self.sim.submitted[self._seen_setpoints :]:
            _check_setpoint(sp)
        self._seen_setpoints = len(self.sim.submitted)
        if len(self.sim.submitted) > 256:
            del self.sim.submitted[:-16]
            self._seen_setpoints = len(self.sim.submitted)
        params = self.sim.params
        for name in params:
            _require(math.isfinite(params[name]), f"parameter {name} = {params[name]}")
        for streams in self.ap._streams.values():
            for name, stream in streams.items():
                iv = stream.interval_s
                _require(iv is None or (math.isfinite(iv) and iv > 0.0), f"stream {name} interval {iv}")

    def check(self) -> None:
        """A (signed, with a key) REQUEST_MESSAGE(AUTOPILOT_VERSION) from the GCS must be ACKed and answered."""
        link = self.ap.onboard
        self.sent[link.name].clear()
        msg = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148.0, 0, 0, 0, 0, 0, 0)
        if self.key is not None:
            from sim_bridge.mavlink.link import signing_timestamp_now

            # Link id 250 is never used by the generator's forged frames: the probe's stream is its own.
            self._probe_ts = max(self._probe_ts + 1, signing_timestamp_now())
            frame = fm.pack(msg, _GCS_SYSID, _GCS_COMPID, 0, self.key, 250, self._probe_ts)
        else:
            frame = fm.pack(msg, _GCS_SYSID, _GCS_COMPID)
        self.ap._handle_datagram(link, frame, ("127.0.0.1", 47001))
        replies = _parse_frames(self.sent[link.name])
        acks = [
            m
            for m in replies
            if m.get_type() == "COMMAND_ACK"
            and m.command == M.MAV_CMD_REQUEST_MESSAGE
            and m.target_system == _GCS_SYSID
            and m.target_component == _GCS_COMPID
        ]
        _require(bool(acks) and acks[-1].result == M.MAV_RESULT_ACCEPTED, f"probe not ACKed: {replies}")
        _require(any(m.get_type() == "AUTOPILOT_VERSION" for m in replies), "probe not answered")
        _require(link.destination == ("127.0.0.1", 47001), f"replies go to {link.destination}")

    def close(self) -> None:
        """Closes the links."""
        self.ap.close()
        self._tmp.cleanup()


def _sim_bridge_generate(rng: random.Random) -> bytes:
    return fm.fuzz_datagram(
        rng,
        _SIM_MSG_IDS,
        [(_GCS_SYSID, _GCS_COMPID), (245, 190), (1, 191)],
        words=_sim_bridge_param_names(),
        overrides_for=_SIM_PINS,
        signed_sources=[(0, _GCS_SYSID, _GCS_COMPID), (1, _GCS_SYSID, _GCS_COMPID), (250, 245, 190)],
    )


# ---------------------------------------------------------------------------------------------- onboard


class OnboardHarness:
    """``AutopilotLink.poll()``, with the UDP read replaced by a queue of datagrams (pymavlink parses them).

    Args:
        signing: configure a signing key (then only correctly signed autopilot traffic may be used).
    """

    def __init__(self, signing: bool = False) -> None:
        from onboard.io.autopilot_link import AutopilotLink

        self._tmp = tempfile.TemporaryDirectory(prefix="fuzz_onboard_")
        self.key: bytes | None = None
        key_path: Path | None = None
        if signing:
            self.key = bytes(range(100, 132))
            key_path = Path(self._tmp.name) / "onboard.key"
            key_path.write_bytes(self.key)
            key_path.chmod(0o600)
        self.now = 1000.0
        self.link = AutopilotLink("udpin:127.0.0.1:0", signing_key_path=key_path, clock=lambda: self.now)
        self._queue: deque[bytes] = deque()
        conn = self.link._conn
        assert conn is not None
        peer = getattr(self.link, "_udp_peer", None)
        if peer is not None:
            # A signed udpin link reads through its own recvfrom wrapper (it tracks the sender): feed that.
            peer._port = _QueueSocket(self._queue)
        else:
            # mavudp.recv_msg reads one datagram per call through recv(); feed ours instead of the socket's.
            conn.recv = lambda n=None: self._queue.popleft() if self._queue else b""
        self.masked: Counter[str] = Counter()
        handle = self.link._handle

        def recording_handle(msg: Any, now: float, result: Any) -> None:
            # poll() counts an exception here as "malformed"; a decoded message should never cause one.
            try:
                handle(msg, now, result)
            except Exception as exc:
                tb = traceback.extract_tb(exc.__traceback__)[-1]
                self.masked[f"{type(exc).__name__} at {Path(tb.filename).name}:{tb.lineno}"] += 1
                raise

        self.link._handle = recording_handle  # type: ignore[method-assign]
        self._probe = 0
        self._probe_ts = 0

    def feed(self, data: bytes) -> None:
        """Queues one datagram and polls."""
        self._queue.append(data)
        self.now += 0.001
        result = self.link.poll()
        _require(not self.masked, f"a handler raised on a decoded message: {dict(self.masked)}")
        for a in result.attitude:
            q = np.asarray(a.quat_enu_flu)
            _require(bool(np.all(np.isfinite(q))) and abs(float(np.linalg.norm(q)) - 1.0) < 1e-6, f"q {q}")
            _require(bool(np.all(np.isfinite(a.rates_flu_rad_s))) and _finite(a.time_s), "attitude sample")
        for p in result.position:
            _require(
                bool(np.all(np.isfinite(p.position_enu_m)) and np.all(np.isfinite(p.velocity_enu_m_s))),
                f"position sample {p}",
            )
        for s in result.imu:
            _require(
                bool(np.all(np.isfinite(s.accel_flu_m_s2)) and np.all(np.isfinite(s.gyro_flu_rad_s))), "imu"
            )
        chunks = self.link._text_chunks
        _require(
            all(len(parts) <= 256 for _, parts, _ in chunks.values()), "STATUSTEXT chunks grow unbounded"
        )

    def _probe_frames(self) -> tuple[bytes, bytes, int]:
        self._probe += 1
        custom_mode = (4 << 16) | (3 << 24) | (self._probe & 0xFFFF)
        hb = M.MAVLink_heartbeat_message(2, 12, 157, custom_mode, 4, 3)
        att = M.MAVLink_attitude_quaternion_message(
            self._probe & 0xFFFFFFFF, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3
        )
        if self.key is None:
            return fm.pack(hb, 1, 1), fm.pack(att, 1, 1), custom_mode
        # The autopilot's own stream (link 0): what a forged frame on that stream must not be able to block.
        self._probe_ts = max(self._probe_ts + 2, _signing_now())
        return (
            fm.pack(hb, 1, 1, 0, self.key, 0, self._probe_ts),
            fm.pack(att, 1, 1, 1, self.key, 0, self._probe_ts + 1),
            custom_mode,
        )

    def check(self) -> None:
        """The autopilot's HEARTBEAT and ATTITUDE_QUATERNION must get through again.

        The link parses each UDP datagram from its first byte, so the very first probe after any junk must
        get through (a byte-stream reader let a truncated frame at the end of a junk datagram swallow the
        probes that followed: the finding this property caught).
        """
        hb, att, custom_mode = self._probe_frames()
        self._queue.append(hb)
        self._queue.append(att + _telemetry_frame(self._probe))
        self.now += 0.001
        result = self.link.poll()
        status = self.link.status
        if status is not None and status.custom_mode == custom_mode and result.attitude:
            return
        raise FuzzFailure(f"the autopilot's traffic is no longer accepted (stats {self.link.stats})")

    def close(self) -> None:
        """Closes the link."""
        self.link.close()
        self._tmp.cleanup()


class _QueueSocket:
    """The ``recvfrom`` of a non-blocking UDP socket, served from a queue (one sender: the autopilot)."""

    def __init__(self, queue: deque[bytes]) -> None:
        self._queue = queue

    def recvfrom(self, _bufsize: int) -> tuple[bytes, tuple[str, int]]:
        if not self._queue:
            raise BlockingIOError(11, "no datagram")
        return self._queue.popleft(), ("127.0.0.1", 14580)


def _telemetry_frame(i: int) -> bytes:
    """Autopilot telemetry of a size that changes from probe to probe, as real traffic's does.

    A stream parser that lost frame alignment in junk resynchronises on the next true frame start; with
    probes of one fixed size a false start could line up with every probe, which real traffic never does.
    """
    msgs = (
        M.MAVLink_system_time_message(i, i),
        M.MAVLink_attitude_message(i, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0),
        M.MAVLink_vfr_hud_message(1.0, 1.0, 90, 50, 10.0, 0.5),
        M.MAVLink_sys_status_message(1, 1, 1, 250, 16000, 100, 90, 0, 0, 0, 0, 0, 0),
    )
    return fm.pack(msgs[i % len(msgs)], 1, 1, i)


def _signing_now() -> int:
    import time

    return int((time.time() - 1420070400) * 100_000)


_ONBOARD_MSG_IDS = (
    M.MAVLINK_MSG_ID_HEARTBEAT,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    M.MAVLINK_MSG_ID_ODOMETRY,
    M.MAVLINK_MSG_ID_HIGHRES_IMU,
    M.MAVLINK_MSG_ID_STATUSTEXT,
    M.MAVLINK_MSG_ID_COMMAND_ACK,
    M.MAVLINK_MSG_ID_COMMAND_LONG,
    M.MAVLINK_MSG_ID_COMMAND_INT,
    M.MAVLINK_MSG_ID_RADIO_STATUS,
)
_ONBOARD_PINS: dict[int, dict[str, Any]] = {
    M.MAVLINK_MSG_ID_ODOMETRY: {"frame_id": [1, 20, 12], "child_frame_id": [1, 12, 20, 8]},
    M.MAVLINK_MSG_ID_COMMAND_ACK: {
        "target_system": [0, 1],
        "target_component": [0, 191],
        "command": [400, 176],
    },
    M.MAVLINK_MSG_ID_COMMAND_LONG: {"target_system": [0, 1], "target_component": [0, 191]},
    M.MAVLINK_MSG_ID_COMMAND_INT: {"target_system": [0, 1], "target_component": [0, 191]},
    M.MAVLINK_MSG_ID_STATUSTEXT: {"id": [0, 1, 2, 65535]},
}


def _onboard_generate(rng: random.Random) -> bytes:
    return fm.fuzz_datagram(
        rng,
        _ONBOARD_MSG_IDS,
        [(1, 1), (255, 190), (245, 190), (1, 191)],
        overrides_for=_ONBOARD_PINS,
        signed_sources=[(0, 1, 1), (1, 1, 1)],
    )


# -------------------------------------------------------------------------------------------- groundstation


class GroundStationHarness:
    """``Monitor._drain()`` (mavutil's parser, then ``GcsState.update`` and the ACK tracking), no socket."""

    def __init__(self) -> None:
        from groundstation.monitor import Monitor, MonitorConfig

        self.now = 1000.0
        self.mon = Monitor(
            MonitorConfig(url="udpin:127.0.0.1:0"), clock=lambda: self.now, wall_clock=lambda: 0.0
        )
        self._queue: deque[bytes] = deque()
        self.mon.conn.recv = lambda n=None: self._queue.popleft() if self._queue else b""
        self._probe = 0

    def feed(self, data: bytes) -> None:
        """Queues one datagram and drains the connection."""
        self._queue.append(data)
        self.now += 0.001
        self.mon._drain()
        st = self.mon.state
        _require(len(st.statustexts) <= st.statustext_max, "statustexts beyond statustext_max")
        _require(
            all(len(parts) <= 256 for _, parts in st._text_chunks.values()),
            "STATUSTEXT chunks grow unbounded",
        )
        if st.latent is not None:
            _require(st.latent.shape == (st.latent_size,) and st.latent.dtype == np.float32, "latent shape")
        _require(isinstance(st.mode, str) and isinstance(st.landed_state_name, str), "mode names")
        st.setpoint_rate_hz(self.now)

    def check(self) -> None:
        """The autopilot's next HEARTBEAT must update the mode (datagrams are parsed alone, see onboard)."""
        self._probe += 1
        custom_mode = (6 << 16) | (self._probe & 0xFFFF)
        hb = fm.pack(M.MAVLink_heartbeat_message(2, 12, 157, custom_mode, 4, 3), 1, 1, self._probe)
        self._queue.append(hb + _telemetry_frame(self._probe))
        self.now += 0.001
        self.mon._drain()
        if self.mon.state.custom_mode == custom_mode:
            return
        raise FuzzFailure("the autopilot's HEARTBEAT is no longer taken")

    def close(self) -> None:
        """Closes the connection."""
        self.mon.close()


_GCS_MSG_IDS = (
    M.MAVLINK_MSG_ID_HEARTBEAT,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    M.MAVLINK_MSG_ID_ATTITUDE,
    M.MAVLINK_MSG_ID_SYS_STATUS,
    M.MAVLINK_MSG_ID_BATTERY_STATUS,
    M.MAVLINK_MSG_ID_HOME_POSITION,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
    M.MAVLINK_MSG_ID_STATUSTEXT,
    M.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY,
    M.MAVLINK_MSG_ID_COMMAND_ACK,
)
_GCS_WORDS = ("lidar_age", "state_age", "dl_miss", "scans", "fault", "goal_idx", "goal_dist", "latent")


def _gcs_generate(rng: random.Random) -> bytes:
    return fm.fuzz_datagram(
        rng,
        _GCS_MSG_IDS,
        [(1, 1), (1, 191), (2, 1)],
        words=_GCS_WORDS,
        overrides_for={
            M.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY: {"array_id": [1]},
            M.MAVLINK_MSG_ID_STATUSTEXT: {"id": [0, 1, 7]},
        },
    )
