"""The serial-line parts of the HIL set-up, without a simulator: the pty null-modem, the autopilot's serial
MAVLink link and the core-pinning launcher. Fast; every wait is bounded.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2

from hil.pin import THREAD_ENV_VARS, parse_cores, pin_command
from hil.pty_bridge import PtyBridge

serial = pytest.importorskip("serial", reason="pyserial is needed for serial links (the sim extra)")

from sim_bridge.mavlink.serial_link import SerialMavlinkLink, parse_serial_device  # noqa: E402


def _read_exactly(port: serial.Serial, n: int, timeout_s: float) -> bytes:
    got = bytearray()
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        got += port.read(n - len(got))
    return bytes(got)


def test_the_bridge_crosses_bytes_over_intact_both_ways() -> None:
    with PtyBridge(baud=None) as bridge:
        a = serial.Serial(bridge.end_a, 921600, timeout=0.1)
        b = serial.Serial(bridge.end_b, 921600, timeout=0.1)
        try:
            # Every byte value, binary-clean: no echo, no CR/LF translation, no flow-control characters eaten.
            payload = bytes(range(256)) * 40
            a.write(payload)
            assert _read_exactly(b, len(payload), 5.0) == payload
            b.write(b"\x11\x13\r\n\x03back")
            assert _read_exactly(a, 9, 5.0) == b"\x11\x13\r\n\x03back"
            # The bridge counts a chunk after writing it, so the reader can see the bytes a moment before the
            # counter moves: wait for it, bounded.
            deadline = time.monotonic() + 2.0
            while bridge.bytes_b_to_a < 9 and time.monotonic() < deadline:
                time.sleep(0.005)
            assert bridge.bytes_a_to_b == len(payload) and bridge.bytes_b_to_a == 9
        finally:
            a.close()
            b.close()


def test_the_bridge_paces_the_line_to_the_baud_rate() -> None:
    baud = 57600  # 5760 B/s at 8N1
    with PtyBridge(baud=baud) as bridge:
        a = serial.Serial(bridge.end_a, baud, timeout=0)
        b = serial.Serial(bridge.end_b, baud, timeout=0.1)
        try:
            payload = os.urandom(5760)
            t0 = time.monotonic()
            a.write(payload)
            got = _read_exactly(b, len(payload), 10.0)
            elapsed = time.monotonic() - t0
        finally:
            a.close()
            b.close()
    assert got == payload
    # One second of line time; a token-bucket burst of a few ms aside, it cannot arrive faster.
    assert elapsed > 0.9, f"{len(payload)} B at {baud} baud took only {elapsed:.2f} s"


def test_bad_bridge_rates_are_refused() -> None:
    with pytest.raises(ValueError, match="baud"):
        PtyBridge(baud=0)


def test_serial_device_specs_parse_and_bad_ones_are_refused() -> None:
    assert parse_serial_device("/dev/ttyTHS1,921600") == ("/dev/ttyTHS1", 921600)
    assert parse_serial_device("/dev/pts/4") == ("/dev/pts/4", 921600)
    assert parse_serial_device("/dev/pts/4", default_baud=57600) == ("/dev/pts/4", 57600)
    with pytest.raises(ValueError, match="not an integer"):
        parse_serial_device("/dev/ttyUSB0,fast")
    with pytest.raises(ValueError, match="positive"):
        parse_serial_device("/dev/ttyUSB0,-5")
    with pytest.raises(ValueError, match="no device"):
        parse_serial_device(",921600")


def test_a_missing_serial_device_is_an_oserror() -> None:
    with pytest.raises(OSError):
        SerialMavlinkLink("onboard", "/dev/does-not-exist-lp", 921600, 1, 1)


def test_the_serial_link_reassembles_frames_split_across_reads_and_sends_whole_frames() -> None:
    with PtyBridge(baud=None) as bridge:
        link = SerialMavlinkLink("onboard", bridge.end_a, 921600, 1, 1)
        peer = serial.Serial(bridge.end_b, 921600, timeout=0.1)
        try:
            tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
            frames = [
                mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(tx),
                mavlink2.MAVLink_statustext_message(6, b"split across reads").pack(tx),
                mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(tx),
            ]
            stream = b"".join(frames)
            got = []
            # Dribble the stream in 7-byte pieces: every frame straddles several reads.
            for i in range(0, len(stream), 7):
                peer.write(stream[i : i + 7])
                peer.flush()
                deadline = time.monotonic() + 2.0
                chunks = []
                while not chunks and time.monotonic() < deadline:
                    chunks = link.receive(16)
                for dg in chunks:
                    msgs, bad = link.parse(dg.data)
                    assert bad == 0
                    got += [m.get_type() for m in msgs]
            assert got == ["HEARTBEAT", "STATUSTEXT", "HEARTBEAT"]
            assert link.destination == (bridge.end_a, 921600)

            out = mavlink2.MAVLink_command_ack_message(400, 0, 0, 0, 1, 191)
            assert link.send(out)
            buf = _read_exactly(peer, 10, 2.0)
            rx = mavlink2.MAVLink(None)
            buf += peer.read(64)
            msgs = rx.parse_buffer(buf) or []
            assert [m.get_type() for m in msgs] == ["COMMAND_ACK"]
            assert msgs[0].get_srcSystem() == 1 and msgs[0].command == 400
        finally:
            link.close()
            peer.close()


def test_a_full_line_drops_whole_messages_and_never_blocks_the_simulator() -> None:
    # A slow line nobody reads: the pty and the bridge fill up, then the link's small TX buffer.
    with PtyBridge(baud=9600) as bridge:
        link = SerialMavlinkLink("onboard", bridge.end_a, 9600, 1, 1, tx_buffer_s=0.1)
        try:
            msg = mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
            t0 = time.monotonic()
            results = [link.send(msg) for _ in range(5000)]
            elapsed = time.monotonic() - t0
        finally:
            link.close()
    assert elapsed < 5.0, f"5000 sends took {elapsed:.1f} s: the link blocked"
    assert not all(results) and link.send_errors == results.count(False) > 0
    assert link.sent == results.count(True)


def test_cores_parse_against_what_this_process_may_use() -> None:
    assert parse_cores("0,1", available={0, 1, 2}) == [0, 1]
    assert parse_cores("2-3,0", available=range(4)) == [0, 2, 3]
    with pytest.raises(ValueError, match="not available"):
        parse_cores("7", available={0, 1})
    with pytest.raises(ValueError, match="not a core number"):
        parse_cores("one", available={0, 1})
    with pytest.raises(ValueError, match="no cores"):
        parse_cores(" , ", available={0, 1})
    with pytest.raises(ValueError, match="not a valid range"):
        parse_cores("3-1", available=range(4))


def test_the_pin_launcher_pins_the_command_and_sizes_its_thread_pools() -> None:
    core = max(os.sched_getaffinity(0))
    probe = (
        "import os, json; print(json.dumps([sorted(os.sched_getaffinity(0)), "
        f"[os.environ[v] for v in {list(THREAD_ENV_VARS)!r}], os.getpid()]))"
    )
    proc = subprocess.run(
        pin_command([core], [sys.executable, "-c", probe]), capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    import json

    cores, threads, _pid = json.loads(proc.stdout)
    assert cores == [core]
    assert threads == ["1"] * len(THREAD_ENV_VARS)


def test_the_pin_launcher_refuses_bad_cores_and_missing_commands() -> None:
    bad = subprocess.run(
        [sys.executable, "-m", "hil.pin", "--cores", "999", "--", "true"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "not available" in bad.stderr
    core = str(min(os.sched_getaffinity(0)))
    missing = subprocess.run(
        [sys.executable, "-m", "hil.pin", "--cores", core, "--", "/nonexistent/lp-cmd"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert missing.returncode == 2 and "cannot run" in missing.stderr


@pytest.mark.parametrize(
    ("spec", "message"),
    [("/dev/does-not-exist-lp,921600", "does-not-exist-lp"), ("/dev/ttyS0,fast", "not an integer")],
)
def test_the_simulator_refuses_a_bad_serial_link_with_a_clear_error(
    tmp_path: Path, spec: str, message: str
) -> None:
    pytest.importorskip("mujoco")
    proc = subprocess.run(
        [
            *[sys.executable, "-m", "sim_bridge.server", "--onboard-serial", spec, "--no-lidar"],
            *["--metadata", str(tmp_path / "m.json"), "--onboard-bind-port", "0", "--gcs-bind-port", "0"],
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert message in proc.stderr and "Traceback" not in proc.stderr
