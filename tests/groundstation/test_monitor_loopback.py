"""The monitor against a small fake PX4 on loopback: tlog round trip, GCS heartbeat, commands, ACKs, retries.

The fake is written here with pymavlink: it speaks first from its own port to the monitor's GCS port (as PX4
does to 14550), answers COMMAND_LONG with COMMAND_ACK to the sender, and can drop or refuse commands.
"""

from __future__ import annotations

import math
import os
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from groundstation.monitor import Monitor, MonitorConfig, ScriptedCommand
from groundstation.px4 import px4_custom_mode
from groundstation.tlog import TlogWriter, read_tlog
from tests.conftest import free_udp_ports

pytestmark = pytest.mark.network


class FakePx4:
    """Sends a heartbeat and a LOCAL_POSITION_NED every 50 ms; ACKs commands per ``policy``."""

    def __init__(self, gcs_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.dest = ("127.0.0.1", gcs_port)
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.sent_frames: list[bytes] = []
        self.received: list[Any] = []
        self.drop_first: set[int] = set()
        self.drop_all: set[int] = set()
        self.refuse: dict[int, int] = {}
        self.in_progress_first: set[int] = set()
        self.custom_mode = px4_custom_mode("AUTO.LOITER")
        self.armed = False
        self._stop = threading.Event()
        self._seen: dict[int, int] = {}
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> FakePx4:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()

    def _send(self, msg: Any, to: tuple[str, int] | None = None) -> None:
        frame = msg.pack(self.mav)
        self.sent_frames.append(bytes(frame))
        self.sock.sendto(frame, to or self.dest)

    def _run(self) -> None:
        next_tx = 0.0
        k = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_tx:
                next_tx = now + 0.05
                base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (128 if self.armed else 0)
                self._send(self.mav.heartbeat_encode(2, 12, base, self.custom_mode, 4))
                self._send(self.mav.local_position_ned_encode(k, 0.1 * k, 0.0, -1.0, 0.0, 0.0, 0.0))
                k += 1
            try:
                data, addr = self.sock.recvfrom(4096)
            except (TimeoutError, OSError):
                continue
            for msg in self.parser.parse_buffer(data) or []:
                self.received.append(msg)
                if msg.get_type() == "COMMAND_LONG":
                    self._on_command(msg, addr)

    def _on_command(self, msg: Any, addr: tuple[str, int]) -> None:
        cmd = int(msg.command)
        self._seen[cmd] = self._seen.get(cmd, 0) + 1
        if cmd in self.drop_all or (cmd in self.drop_first and self._seen[cmd] == 1):
            return  # lost on the link: the station must retry
        if cmd in self.in_progress_first and self._seen[cmd] == 1:
            # IN_PROGRESS at 0.2 s, the final ACK at 0.4 s: past the station's 0.3 s ACK timeout, so only an
            # IN_PROGRESS that restarts the timeout keeps it from resending.
            time.sleep(0.2)
            self._send(
                self.mav.command_ack_encode(cmd, 5, 50, 0, msg.get_srcSystem(), msg.get_srcComponent()), addr
            )
            time.sleep(0.2)
        result = self.refuse.get(cmd, 0)
        if result == 0 and cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = msg.param1 == 1.0
        self._send(
            self.mav.command_ack_encode(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()), addr
        )


@pytest.fixture
def link(tmp_path: Path):
    (port,) = free_udp_ports(1)
    mon = Monitor(
        MonitorConfig(url=f"udpin:127.0.0.1:{port}", tlog_path=tmp_path / "f.tlog", ack_timeout_s=0.3)
    )
    fake = FakePx4(port).start()
    try:
        yield mon, fake
    finally:
        fake.stop()
        mon.close()


def test_tlog_writer_round_trip_with_pymavlink(tmp_path: Path) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [
        mav.heartbeat_encode(2, 12, 1, px4_custom_mode("OFFBOARD"), 4),
        mav.local_position_ned_encode(10, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3),
        mav.statustext_encode(6, b"hello", 0, 0),
        mav.debug_float_array_encode(5, b"latent", 1, [0.5] * 50 + [0.0] * 8),
    ]
    frames = [bytes(m.pack(mav)) for m in msgs]
    path = tmp_path / "w.tlog"
    with TlogWriter(path) as w:
        for i, f in enumerate(frames):
            w.write(f, wall_time_s=1_700_000_000.0 + 0.25 * i)
    # The file is exactly MAVProxy's layout: big-endian µs stamp + raw frame, back to back.
    raw = path.read_bytes()
    assert raw[:8] == (1_700_000_000_000_000).to_bytes(8, "big")
    assert len(raw) == sum(8 + len(f) for f in frames)
    # pymavlink's own reader gives the same messages and timestamps.
    conn = mavutil.mavlink_connection(str(path))
    got = []
    while (m := conn.recv_match()) is not None:
        got.append(m)
    conn.close()
    assert [m.get_type() for m in got] == [
        "HEARTBEAT",
        "LOCAL_POSITION_NED",
        "STATUSTEXT",
        "DEBUG_FLOAT_ARRAY",
    ]
    assert [bytes(m.get_msgbuf()) for m in got] == frames
    assert [m._timestamp for m in got] == pytest.approx([1_700_000_000.0 + 0.25 * i for i in range(4)])
    assert [t for t, _ in read_tlog(path)] == pytest.approx([1_700_000_000.0 + 0.25 * i for i in range(4)])


def test_monitor_records_a_tlog_pymavlink_replays_in_the_same_order(link: tuple[Monitor, FakePx4]) -> None:
    mon, fake = link
    assert mon.wait_for(lambda s: s.autopilot.heartbeats >= 10, 5.0)
    handle = mon.run_command("arm", timeout_s=3.0)
    assert handle.accepted
    mon.poll(0.3)
    mon.close()
    tlog = mon.config.tlog_path
    assert tlog is not None
    conn = mavutil.mavlink_connection(str(tlog))
    replay = []
    while (m := conn.recv_match()) is not None:
        replay.append(m)
    conn.close()
    from_fake = [bytes(m.get_msgbuf()) for m in replay if m.get_srcSystem() == 1]
    # Every frame the monitor received is in the log, in order: a contiguous run of what the fake sent.
    assert len(from_fake) == mon.received >= 20
    start = fake.sent_frames.index(from_fake[0])
    assert fake.sent_frames[start : start + len(from_fake)] == from_fake
    # What the station sent is logged too (as MAVProxy does): its GCS heartbeat and the command.
    ours = [m for m in replay if m.get_srcSystem() == 255]
    assert {m.get_type() for m in ours} >= {"HEARTBEAT", "COMMAND_LONG"}
    assert all(m.get_srcComponent() == 190 for m in ours)
    hb = next(m for m in ours if m.get_type() == "HEARTBEAT")
    assert hb.type == mavlink2.MAV_TYPE_GCS
    stamps = [m._timestamp for m in replay]
    assert stamps == sorted(stamps) and stamps[-1] - stamps[0] < 30


def test_gcs_heartbeat_reaches_the_autopilot(link: tuple[Monitor, FakePx4]) -> None:
    mon, fake = link
    end = time.monotonic() + 3.0
    while time.monotonic() < end and sum(m.get_type() == "HEARTBEAT" for m in fake.received) < 2:
        mon.poll(0.05)
    hbs = [m for m in fake.received if m.get_type() == "HEARTBEAT"]
    assert len(hbs) >= 2
    assert hbs[0].get_srcSystem() == 255 and hbs[0].type == mavlink2.MAV_TYPE_GCS


def test_commands_ack_feedback_retry_and_refusal(link: tuple[Monitor, FakePx4]) -> None:
    mon, fake = link
    fake.drop_first.add(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM)
    fake.refuse[mavlink2.MAV_CMD_DO_SET_MODE] = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    fake.in_progress_first.add(mavlink2.MAV_CMD_NAV_TAKEOFF)
    events: list[str] = []
    mon.on_event = events.append
    assert mon.wait_for(lambda s: s.autopilot.heartbeats >= 1, 5.0)
    arm = mon.run_command("arm", timeout_s=3.0)
    assert arm.accepted and arm.attempts == 2  # the first COMMAND_LONG was lost; the retry got through
    assert mon.wait_for(lambda s: s.armed, 2.0)
    offboard = mon.run_command("offboard", timeout_s=3.0)
    assert offboard.done and not offboard.accepted and offboard.result_name == "TEMPORARILY_REJECTED"
    takeoff = mon.run_command("takeoff", timeout_s=3.0)
    assert takeoff.accepted and takeoff.attempts == 1 and takeoff.progress == 50  # IN_PROGRESS: no resend
    assert any(e.startswith("arm: ACCEPTED (2 tries") for e in events)
    assert any(e.startswith("offboard: TEMPORARILY_REJECTED") for e in events)
    sent = [m for m in fake.received if m.get_type() == "COMMAND_LONG"]
    arm_msgs = [m for m in sent if m.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM]
    assert [m.confirmation for m in arm_msgs] == [0, 1] and arm_msgs[0].param1 == 1.0
    mode = next(m for m in sent if m.command == mavlink2.MAV_CMD_DO_SET_MODE)
    # DO_SET_MODE OFFBOARD: custom mode enabled (and armed), main mode 6 in param2.
    assert int(mode.param1) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and mode.param2 == 6.0
    assert all(m.target_system == 1 and m.target_component == 1 for m in sent)
    tk = next(m for m in sent if m.command == mavlink2.MAV_CMD_NAV_TAKEOFF)
    assert math.isnan(tk.param7)  # the autopilot's MIS_TAKEOFF_ALT


def test_a_silent_autopilot_gives_no_ack_after_the_retries(tmp_path: Path) -> None:
    (port,) = free_udp_ports(1)
    with Monitor(MonitorConfig(url=f"udpin:127.0.0.1:{port}", ack_timeout_s=0.1)) as mon:
        fake = FakePx4(port).start()
        try:
            assert mon.wait_for(lambda s: s.autopilot.heartbeats >= 1, 5.0)
            fake.drop_all.add(mavlink2.MAV_CMD_NAV_LAND)
            land = mon.run_command("land", timeout_s=3.0)
            assert land.done and land.result is None and land.result_name == "NO_ACK" and land.attempts == 3
        finally:
            fake.stop()


def test_scripted_command_syntax() -> None:
    assert ScriptedCommand.parse("arm") == ScriptedCommand("arm", None)
    assert ScriptedCommand.parse("LAND@12.5") == ScriptedCommand("land", 12.5)
    with pytest.raises(ValueError, match="unknown command"):
        ScriptedCommand.parse("flip")
    with pytest.raises(ValueError):
        ScriptedCommand.parse("land@-1")


@pytest.mark.slow
def test_cli_plain_records_and_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    (port,) = free_udp_ports(1)
    tlog = tmp_path / "cli.tlog"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "groundstation.monitor",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--plain",
            "--tlog",
            str(tlog),
            "--command",
            "arm",
            "--duration",
            "30",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    time.sleep(1.0)
    fake = FakePx4(port).start()
    try:
        time.sleep(2.5)
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    finally:
        fake.stop()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "mode=AUTO.LOITER" in out and "[gcs] arm: ACCEPTED" in out
    assert sum(1 for _ in read_tlog(tlog)) > 20


def test_plain_line_and_live_view_show_the_state(tmp_path: Path) -> None:
    from rich.console import Console

    from groundstation.display import LatentCache, dashboard, plain_line
    from groundstation.latent_view import LatentDecoder
    from onboard.testing_models import build_test_decoder

    build_test_decoder(tmp_path / "decoder.onnx")
    cache = LatentCache(LatentDecoder(tmp_path / "decoder.onnx"))
    (port,) = free_udp_ports(1)
    with Monitor(MonitorConfig(url=f"udpin:127.0.0.1:{port}")) as mon:
        ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        ob = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        parser = mavlink2.MAVLink(None)
        msgs = [
            (ap, ap.heartbeat_encode(2, 12, 129, px4_custom_mode("OFFBOARD"), 4)),
            (ob, ob.heartbeat_encode(18, 8, 0, 0, 4)),
            (ap, ap.local_position_ned_encode(0, 1.0, 2.0, -1.5, 0.0, 0.0, 0.0)),
            (ob, ob.named_value_float_encode(0, b"goal_idx", 2.0)),
            (ob, ob.named_value_float_encode(0, b"goal_dist", 3.5)),
            (ob, ob.statustext_encode(4, b"brake-and-hover: LIDAR_STALE", 0, 0)),
            (ob, ob.debug_float_array_encode(0, b"latent", 1, [0.1] * 58)),
        ]
        for mav, msg in msgs:
            (parsed,) = parser.parse_buffer(msg.pack(mav))
            mon.state.update(parsed, now=100.0)
        line = plain_line(mon.state, 12.0, cache, now=100.5)
        assert "AP ok 0.5s" in line and "OB ok 0.5s" in line and "mode=OFFBOARD" in line and "armed=1" in line
        assert "enu=(2.00,1.00,1.50)m" in line and "goal=2 dist=3.50m" in line and "latent age=0.5s" in line
        console = Console(width=140, height=50, record=True, color_system=None)
        console.print(dashboard(mon, cache, 100.5, 12.0))
        screen = console.export_text()
        assert "OFFBOARD" in screen and "goal_dist" in screen and "LIDAR_STALE" in screen
        assert "latent top view (max)" in screen and "\u2580" in screen


def test_a_datagram_ending_in_a_partial_frame_does_not_hold_back_the_queue() -> None:
    # pymavlink's UDP reader answers None for a datagram that ends inside a frame; the drain must go on
    # reading what is queued behind it rather than wait for the next poll.
    (port,) = free_udp_ports(1)
    with Monitor(MonitorConfig(url=f"udpin:127.0.0.1:{port}")) as mon:
        ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(bytes.fromhex("fd08000000010100"), ("127.0.0.1", port))
            for t_ms in range(6):
                frame = ap.local_position_ned_encode(t_ms, 1.0, 2.0, -1.5, 0.0, 0.0, 0.0).pack(ap)
                sock.sendto(frame, ("127.0.0.1", port))
        fd = mon.conn.port.fileno()
        assert select.select([fd], [], [], 2.0)[0], "nothing arrived on loopback"
        n = mon.poll(timeout_s=0.0)  # one drain: everything already queued must be read
        assert n >= 5 and mon.state.message_counts.get("LOCAL_POSITION_NED", 0) >= 5, mon.state.message_counts
