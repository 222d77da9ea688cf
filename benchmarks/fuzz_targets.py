"""Fuzz harnesses of every parser that faces the outside, shared by ``tests/fuzz`` and ``benchmarks.fuzz_parsers``.

Each harness drives one parser through the entry point its network or file data really takes, in process and
without sockets (the socket read is replaced by a queue, the send by a capture), and checks one property:

    for any input the parser accepts it or rejects it cleanly (a documented exception, or the input is
    dropped and a counter goes up); it never raises anything else, never hangs, and never leaves corrupted
    state behind: what it accepted is sane (finite, in range), and a valid input fed afterwards is still
    processed correctly.

``Harness.feed(data)`` raises :class:`FuzzFailure` when the property is broken (and lets any unexpected
exception escape, which is the same verdict); ``Harness.check()`` feeds a valid probe and checks the result.
A :class:`Target` bundles a harness factory with the input generator and the valid seeds the long run
mutates.

Parsers: the MAVLink handlers of ``sim_bridge.mavlink`` (both links, unsigned and signed), of
``onboard.io.autopilot_link`` (unsigned and signed) and of the ground station (``groundstation.monitor`` +
``groundstation.state``), the Ouster packet intake (``onboard.io.lidar_receiver``), the goal/mission file
(``onboard.mission``), the model contract reader (``onboard.contract``) and the dataset manifest
(``training.dataset.store``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import tempfile
import traceback
from collections import Counter, deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Protocol

# The ground station sets this before importing mavutil; do the same so import order does not matter.
os.environ.setdefault("MAVLINK20", "1")

import numpy as np
from pymavlink.dialects.v20 import common as M

from benchmarks import fuzz_mavlink as fm


class FuzzFailure(AssertionError):
    """The property is broken: an accepted input left bad state, or a valid input was not processed."""


class FuzzHang(Exception):
    """One input ran past the per-input time limit."""


@contextlib.contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    """Raises :class:`FuzzHang` inside the block after ``seconds`` (SIGALRM; main thread only, POSIX).

    A hang in native code that never returns to the interpreter is not caught here; the long run's parent
    process watches for that.
    """
    if seconds <= 0 or not hasattr(signal, "setitimer"):
        yield
        return

    def _alarm(_signum: int, _frame: FrameType | None) -> None:
        raise FuzzHang(f"input ran longer than {seconds} s")

    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)


class Harness(Protocol):
    """One parser under test, with its state."""

    def feed(self, data: bytes) -> None:
        """Feeds one input; raises FuzzFailure (or the parser's unexpected exception) on a violation."""

    def check(self) -> None:
        """Feeds a valid probe and raises FuzzFailure unless it is processed correctly."""

    def close(self) -> None:
        """Releases sockets and files."""


@dataclass
class Target:
    """A parser to fuzz.

    Attributes:
        name: short name (the JSON summary's key).
        parser: what is fuzzed, for the report.
        make: builds a fresh harness.
        generate: draws one input (structured and mutated inputs, not only random bytes).
        check_every: inputs between recovery probes in the long run (probes are slow for some targets).
    """

    name: str
    parser: str
    make: Callable[[], Harness]
    generate: Callable[[random.Random], bytes]
    check_every: int = 1


def _finite(*values: float) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise FuzzFailure(message)


def _parse_frames(chunks: Sequence[bytes]) -> list[Any]:
    """Decodes captured outgoing datagrams (what a peer would receive)."""
    mav = M.MAVLink(None)
    mav.robust_parsing = True
    out: list[Any] = []
    for chunk in chunks:
        out.extend(mav.parse_buffer(chunk) or [])
    return [m for m in out if m.get_type() != "BAD_DATA"]


def _byte_mutate(rng: random.Random, data: bytes) -> bytes:
    """Generic byte-level mutations of a seed (flip, overwrite, insert, delete, duplicate a slice)."""
    buf = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(6)
        if op == 0 and buf:
            i = rng.randrange(len(buf))
            buf[i] ^= 1 << rng.randrange(8)
        elif op == 1 and buf:
            buf[rng.randrange(len(buf))] = rng.randrange(256)
        elif op == 2:
            i = rng.randrange(len(buf) + 1)
            buf[i:i] = rng.randbytes(rng.randint(1, 8))
        elif op == 3 and buf:
            i = rng.randrange(len(buf))
            del buf[i : i + rng.randint(1, 16)]
        elif op == 4 and buf:
            i = rng.randrange(len(buf))
            j = min(len(buf), i + rng.randint(1, 32))
            k = rng.randrange(len(buf) + 1)
            buf[k:k] = buf[i:j]
        else:
            del buf[rng.randrange(len(buf) + 1) :]
    return bytes(buf)


# ================================================================================================ MAVLink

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


# ================================================================================================== LiDAR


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


# ============================================================================================= files (JSON)


def _random_json(rng: random.Random, depth: int = 0) -> Any:
    """A random JSON value, biased to the numbers and types validators trip over."""
    r = rng.random()
    if depth > 3 or r < 0.5:
        return rng.choice(
            (
                0,
                1,
                -1,
                True,
                False,
                None,
                "",
                "x",
                "hover",
                "land",
                "agent",
                "ENU",
                "latent",
                0.2,
                1e308,
                -1e308,
                5e-324,
                2**63,
                10**40,
                -(10**40),
                rng.uniform(-100, 100),
                rng.randint(-(2**70), 2**70),
            )
        )
    if r < 0.75:
        return [_random_json(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    return {
        rng.choice(("a", "goals", "size", "name", "", "0")): _random_json(rng, depth + 1) for _ in range(3)
    }


def _json_tree_mutate(rng: random.Random, doc: Any) -> Any:
    """Structure-aware mutation: replace, delete or add one node somewhere in a JSON document."""
    if isinstance(doc, dict) and doc and rng.random() < 0.8:
        key = rng.choice(list(doc))
        op = rng.random()
        if op < 0.15:
            del doc[key]
        elif op < 0.25:
            doc[rng.choice(("extra", key + "_", ""))] = _random_json(rng)
        elif op < 0.6:
            doc[key] = _random_json(rng)
        else:
            doc[key] = _json_tree_mutate(rng, doc[key])
        return doc
    if isinstance(doc, list) and doc and rng.random() < 0.8:
        i = rng.randrange(len(doc))
        op = rng.random()
        if op < 0.15:
            del doc[i]
        elif op < 0.25:
            doc.insert(i, _random_json(rng))
        elif op < 0.6:
            doc[i] = _random_json(rng)
        else:
            doc[i] = _json_tree_mutate(rng, doc[i])
        return doc
    return _random_json(rng)


# Text tokens that break naive readers: huge integers (float conversion overflows), non-finite literals,
# deep nesting (recursion), numbers past the int-string limit, invalid UTF-8.
_HOSTILE_SNIPPETS: tuple[bytes, ...] = (
    b"1" * 400,
    b"-" + b"9" * 330,
    b"1e999",
    b"-1e999",
    b"NaN",
    b"Infinity",
    b"-Infinity",
    b"nan",
    b"inf",
    b"9" * 5000,
    b"[" * 100_000,
    b'{"a":' * 50_000,
    b"\xff\xfe\xc3\x28",
    b'"\\ud800"',
    b"\x00",
    b"0x10",
    b"1_000",
    b"2024-01-01T00:00:00Z",
)


def _text_mutate(rng: random.Random, seed: bytes) -> bytes:
    """Replaces a number or a slice of a text document with a hostile snippet, or mutates its bytes."""
    if rng.random() < 0.5:
        return _byte_mutate(rng, seed)
    snippet = rng.choice(_HOSTILE_SNIPPETS)
    digits = [i for i, c in enumerate(seed) if 48 <= c <= 57]
    if digits and rng.random() < 0.7:
        i = rng.choice(digits)
        j = i
        while j < len(seed) and (48 <= seed[j] <= 57 or seed[j] in b".eE-+"):
            j += 1
        return seed[:i] + snippet + seed[j:]
    i = rng.randrange(len(seed) + 1)
    return seed[:i] + snippet + seed[i + rng.randint(0, 8) :]


def _json_generate(rng: random.Random, seeds: Sequence[Any]) -> bytes:
    r = rng.random()
    seed = json.loads(json.dumps(rng.choice(seeds)))
    if r < 0.1:
        return rng.randbytes(rng.randint(0, 200))
    if r < 0.55:
        for _ in range(rng.randint(1, 3)):
            seed = _json_tree_mutate(rng, seed)
        return json.dumps(seed).encode()
    return _text_mutate(rng, json.dumps(seed).encode())


# ----------------------------------------------------------------------------------------------- mission

_MISSION_SEEDS: tuple[Any, ...] = (
    {"goals": [[0.0, 6.0, 1.5], [2.0, 12.0, 1.5]], "reach_radius_m": 1.0, "on_complete": "hover"},
    {"goals": [[1, 2, 3]], "on_complete": "land"},
    {"goals": [[0.0, 0.0, 1.0]]},
    {
        "goals": [[0.0, 6.0, 1.5]],
        "map": {
            "bounds_enu_m": [[-9.5, -9.5, 0.5], [9.5, 9.5, 5.5]],
            "keep_out": [{"name": "pillar", "min_enu_m": [-0.9, 3.1, 0.0], "max_enu_m": [0.9, 4.9, 6.0]}],
        },
    },
)
_TOML_SEEDS: tuple[bytes, ...] = (
    b'goals = [[0.0, 6.0, 1.5], [2.0, 12.0, 1.5]]\nreach_radius_m = 1.0\non_complete = "hover"\n',
    b'goals = [[1, 2, 3]]\non_complete = "land"\n',
    b"goals = [\n  [0.0, 0.0, 1.0],\n]\n",
    b"goals = [[0.0, 6.0, 1.5]]\n[map]\nbounds_enu_m = [[-9.5, -9.5, 0.5], [9.5, 9.5, 5.5]]\n"
    b'keep_out = [{name = "pillar", min_enu_m = [-0.9, 3.1, 0.0], max_enu_m = [0.9, 4.9, 6.0]}]\n',
)


class MissionHarness:
    """``load_mission`` on a .json or a .toml file, and ``parse_goals`` (the ``--goals`` string).

    The first input byte picks the reader (``"{"``/others: JSON file, ``"#"``/``"g"``: TOML file, ``";"``: the
    goal string), the rest is the file content.
    """

    def __init__(self) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix="fuzz_mission_")
        self._dir = Path(self._tmp.name)
        self.outcomes: Counter[str] = Counter()

    def feed(self, data: bytes) -> None:
        """Parses one mission; accepted missions must make a working sequencer."""
        from onboard.mission import GoalSequencer, Mission, MissionError, load_mission, parse_goals

        kind = data[:1]
        mission: Mission | None = None
        goals = None
        try:
            if kind == b";":
                goals = parse_goals(data[1:].decode("utf-8", "replace"))
            else:
                path = self._dir / ("m.toml" if kind in (b"#", b"g") else "m.json")
                path.write_bytes(data if kind != b"#" else data[1:])
                mission = load_mission(path)
        except MissionError:
            self.outcomes["rejected"] += 1
            return
        self.outcomes["accepted"] += 1
        if goals is not None:
            _require(
                len(goals) > 0 and all(g.shape == (3,) and bool(np.all(np.isfinite(g))) for g in goals),
                "goals",
            )
            GoalSequencer(goals).update(np.zeros(3))
            return
        assert mission is not None
        _require(
            all(g.shape == (3,) and bool(np.all(np.isfinite(g))) for g in mission.goals), "mission goals"
        )
        _require(math.isfinite(mission.reach_radius_m) and mission.reach_radius_m > 0, "reach radius")
        _require(mission.on_complete in ("hover", "land"), f"on_complete {mission.on_complete!r}")
        seq = GoalSequencer.from_mission(mission)
        seq.update(mission.goals[0])

    def check(self) -> None:
        """A valid file still loads to the expected mission."""
        from onboard.mission import load_mission

        path = self._dir / "probe.toml"
        path.write_bytes(_TOML_SEEDS[0])
        m = load_mission(path)
        _require(len(m.goals) == 2 and m.goals[1].tolist() == [2.0, 12.0, 1.5], f"probe mission {m}")

    def close(self) -> None:
        """Removes the temporary folder."""
        self._tmp.cleanup()


def _mission_generate(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.15:
        return b"#" + _text_mutate(rng, rng.choice(_TOML_SEEDS))
    if r < 0.25:
        text = ";".join(
            ",".join(str(_random_json(rng, 4)) for _ in range(rng.choice((2, 3, 3, 4)))) for _ in range(2)
        )
        return b";" + _text_mutate(rng, text.encode()) if rng.random() < 0.5 else b";" + text.encode()
    return _json_generate(rng, _MISSION_SEEDS)


# ---------------------------------------------------------------------------------------------- contract


def _contract_seeds() -> list[Any]:
    from onboard.contract import ActionSpec, ModelContract, ObservationSlice

    agent = ModelContract(
        role="agent",
        observation=(
            ObservationSlice("latent", 50, 1.0, "-"),
            ObservationSlice("goal_minus_position", 3, 0.1, "ENU"),
            ObservationSlice("velocity", 3, 0.5, "ENU"),
        ),
        action=ActionSpec(),
        control_rate_hz=10.0,
        training={"worlds": ["room"], "samples": 1000},
        metrics={"success_rate": 0.9},
    )
    return [agent.to_dict(), ModelContract(role="encoder").to_dict(), ModelContract(role="decoder").to_dict()]


class ContractHarness:
    """``contract_from_metadata``: the JSON of the ``latentpilot.contract`` entry of an ONNX file."""

    def __init__(self) -> None:
        self.outcomes: Counter[str] = Counter()

    def feed(self, data: bytes) -> None:
        """Reads one contract; an accepted one must survive its own JSON round trip."""
        from onboard.contract import CONTRACT_KEY, ContractError, ModelContract, contract_from_metadata

        # onnxruntime hands metadata values over as str (protobuf strings are UTF-8).
        text = data.decode("utf-8", "replace")
        try:
            contract = contract_from_metadata({CONTRACT_KEY: text}, "fuzz.onnx")
        except ContractError:
            self.outcomes["rejected"] += 1
            return
        self.outcomes["accepted"] += 1
        again = ModelContract.from_json(contract.to_json())
        _require(again == contract, "contract does not survive its JSON round trip")

    def check(self) -> None:
        """A valid agent contract still reads."""
        from onboard.contract import CONTRACT_KEY, contract_from_metadata

        c = contract_from_metadata({CONTRACT_KEY: json.dumps(_contract_seeds()[0])}, "probe.onnx")
        _require(c.role == "agent" and c.observation_size == 56, f"probe contract {c}")

    def close(self) -> None:
        """Nothing to release."""


_CONTRACT_SEEDS: list[Any] | None = None


def _contract_generate(rng: random.Random) -> bytes:
    global _CONTRACT_SEEDS
    if _CONTRACT_SEEDS is None:
        _CONTRACT_SEEDS = _contract_seeds()
    return _json_generate(rng, _CONTRACT_SEEDS)


# ---------------------------------------------------------------------------------------------- manifest


def _manifest_seed(root: Path) -> dict[str, Any]:
    """Writes a tiny valid dataset (one train and one val shard) under ``root``; returns its manifest dict."""
    from training.dataset.packing import GRID_SHAPE_ZYX, packed_size
    from training.dataset.store import FileRecord, Manifest, ShardRecord, npy_bytes, sha256_bytes, shard_paths

    shards: dict[str, dict[int, ShardRecord]] = {}
    rng = np.random.default_rng(0)
    for split in ("train", "val"):
        occ_path, obs_path = shard_paths(split, 0)
        (root / split).mkdir(exist_ok=True)
        occ = npy_bytes(rng.integers(0, 256, size=(2, packed_size(GRID_SHAPE_ZYX)), dtype=np.uint8))
        (root / occ_path).write_bytes(occ)
        observed = None
        if split == "val":
            obs = npy_bytes(np.full((2, packed_size(GRID_SHAPE_ZYX)), 255, dtype=np.uint8))
            (root / obs_path).write_bytes(obs)
            observed = FileRecord(obs_path, sha256_bytes(obs), len(obs))
        shards[split] = {
            0: ShardRecord(
                split,
                0,
                2,
                FileRecord(occ_path, sha256_bytes(occ), len(occ)),
                observed,
                world_seeds=[1, 2],
                world_kinds=["room", "cave"],
                episode_samples=[1, 1],
                episodes=2,
            )
        }
    manifest = Manifest(
        identity={"grid_shape_zyx": list(GRID_SHAPE_ZYX)}, plan={"train": 1, "val": 1}, shards=shards
    )
    return manifest.to_dict()


class ManifestHarness:
    """``Manifest.load`` and ``ShardedOccupancyDataset`` on a ``manifest.json`` next to two real shards."""

    def __init__(self) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix="fuzz_manifest_")
        self.root = Path(self._tmp.name)
        self.seed = _manifest_seed(self.root)
        self.outcomes: Counter[str] = Counter()

    def feed(self, data: bytes) -> None:
        """Loads one manifest; an accepted one must be usable (summary, save, open its splits)."""
        from training.dataset.store import Manifest, ShardedOccupancyDataset

        (self.root / "manifest.json").write_bytes(data)
        try:
            manifest = Manifest.load(self.root)
        except ValueError:  # documented: "not a manifest of this format" (DatasetIntegrityError is one too)
            self.outcomes["rejected"] += 1
            return
        self.outcomes["accepted"] += 1
        json.dumps(manifest.to_dict())
        manifest.summary()
        for split in manifest.plan:
            try:
                ds = ShardedOccupancyDataset(self.root, split, verify=True, allow_incomplete=True)
            except ValueError:  # DatasetIntegrityError: a shard missing, truncated or with another checksum
                self.outcomes["split_refused"] += 1
                continue
            self.outcomes["split_opened"] += 1
            if len(ds) > 0:
                grids = ds[[0, len(ds) - 1]]
                _require(grids.shape == (2, *ds.grid_shape), f"grids {grids.shape}")
                ds.observed_mask([0])

    def check(self) -> None:
        """The valid manifest still opens both splits."""
        from training.dataset.store import ShardedOccupancyDataset

        (self.root / "manifest.json").write_text(json.dumps(self.seed))
        _require(len(ShardedOccupancyDataset(self.root, "train")) == 2, "probe dataset")
        _require(ShardedOccupancyDataset(self.root, "val").has_observed_mask, "probe observed mask")

    def close(self) -> None:
        """Removes the dataset."""
        self._tmp.cleanup()


_MANIFEST_SEEDS: list[Any] | None = None


def _manifest_generate(rng: random.Random) -> bytes:
    global _MANIFEST_SEEDS
    if _MANIFEST_SEEDS is None:
        with tempfile.TemporaryDirectory() as tmp:
            _MANIFEST_SEEDS = [_manifest_seed(Path(tmp))]
    return _json_generate(rng, _MANIFEST_SEEDS)


# ================================================================================================ registry


@dataclass
class _Registry:
    targets: dict[str, Target] = field(default_factory=dict)

    def add(self, target: Target) -> None:
        self.targets[target.name] = target


def all_targets() -> dict[str, Target]:
    """Every fuzz target by name, in report order."""
    reg = _Registry()
    reg.add(
        Target(
            "sim_bridge_mavlink",
            "sim_bridge.mavlink MavlinkAutopilot._handle_datagram",
            SimBridgeHarness,
            _sim_bridge_generate,
        )
    )
    reg.add(
        Target(
            "sim_bridge_mavlink_signed",
            "sim_bridge.mavlink, both links with a signing key",
            lambda: SimBridgeHarness(signing=True),
            _sim_bridge_generate,
        )
    )
    reg.add(
        Target(
            "onboard_mavlink",
            "onboard.io.autopilot_link AutopilotLink.poll",
            OnboardHarness,
            _onboard_generate,
        )
    )
    reg.add(
        Target(
            "onboard_mavlink_signed",
            "onboard.io.autopilot_link with a signing key",
            lambda: OnboardHarness(signing=True),
            _onboard_generate,
        )
    )
    reg.add(
        Target(
            "groundstation_mavlink",
            "groundstation Monitor._drain + GcsState.update",
            GroundStationHarness,
            _gcs_generate,
        )
    )
    reg.add(
        Target(
            "lidar_packets",
            "onboard.io.lidar_receiver LidarFrameAssembler.add_packet",
            LidarHarness,
            _lidar_generate,
            200,
        )
    )
    reg.add(
        Target(
            "mission_file",
            "onboard.mission load_mission (.json/.toml), parse_goals",
            MissionHarness,
            _mission_generate,
            100,
        )
    )
    reg.add(
        Target(
            "model_contract",
            "onboard.contract contract_from_metadata",
            ContractHarness,
            _contract_generate,
            100,
        )
    )
    reg.add(
        Target(
            "dataset_manifest",
            "training.dataset.store Manifest.load + ShardedOccupancyDataset",
            ManifestHarness,
            _manifest_generate,
            100,
        )
    )
    return reg.targets
