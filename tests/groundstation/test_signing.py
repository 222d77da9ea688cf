"""Signing key files (one set of rules for the SITL, the onboard runtime and the ground station) and the
ground station's signed link against a third process on loopback."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from groundstation.monitor import Monitor, MonitorConfig
from groundstation.signing import load_signing_key as gcs_loader
from onboard.io.autopilot_link import load_signing_key as onboard_loader
from sim_bridge.mavlink.config import load_signing_key as sim_loader
from tests.conftest import signing_ticks

pytestmark = pytest.mark.network

KEY = bytes(range(200, 232))
LOADERS: dict[str, Callable[[Path], bytes]] = {
    "sim": sim_loader,
    "onboard": onboard_loader,
    "gcs": gcs_loader,
}


def _write(path: Path, content: bytes, mode: int = 0o600) -> Path:
    path.write_bytes(content)
    os.chmod(path, mode)
    return path


def _no_key_in(text: str) -> None:
    assert KEY.hex() not in text.lower() and KEY.hex().upper() not in text and str(KEY) not in text


@pytest.mark.parametrize("which", sorted(LOADERS))
def test_key_file_rules_are_the_same_in_every_package(which: str, tmp_path: Path) -> None:
    load = LOADERS[which]
    assert load(_write(tmp_path / "raw.key", KEY)) == KEY
    assert load(_write(tmp_path / "hex.key", b"  " + KEY.hex().encode() + b"\n")) == KEY
    for mode in (0o640, 0o604, 0o660):
        with pytest.raises(PermissionError, match="chmod 600") as perm:
            load(_write(tmp_path / f"open{mode:o}.key", KEY.hex().encode(), mode))
        _no_key_in(str(perm.value))
    for bad in (KEY[:31], KEY + b"\x00", b"z" * 64, KEY.hex().encode()[:62]):
        with pytest.raises(ValueError) as val:
            load(_write(tmp_path / "bad.key", bad))
        _no_key_in(str(val.value))
    with pytest.raises(FileNotFoundError):
        load(tmp_path / "missing.key")
    link = tmp_path / "link.key"
    link.symlink_to(_write(tmp_path / "target.key", KEY))
    with pytest.raises(OSError):
        load(link)  # a symbolic link could be swapped between the permission check and the read
    fifo = tmp_path / "fifo.key"
    os.mkfifo(fifo, 0o600)
    with pytest.raises(ValueError, match="not a regular file"):
        load(fifo)  # refused at once, not a start-up hanging on a pipe


class FakeVehicle:
    """The autopilot on the GCS link with the key: a raw socket and a signing encoder."""

    def __init__(self, gcs_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", gcs_port)
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.signing.secret_key = KEY
        self.mav.signing.link_id = 1
        self.mav.signing.timestamp = signing_ticks()
        self.mav.signing.sign_outgoing = True

    def frame(self, msg: Any) -> bytes:
        data: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def heartbeat(self, base_mode: int, custom_mode: int) -> Any:
        return mavlink2.MAVLink_heartbeat_message(2, 12, base_mode, custom_mode, 4, 3)

    def received(self) -> list[bytes]:
        out = []
        while True:
            try:
                out.append(self.sock.recv(65535))
            except BlockingIOError:
                return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def signed_gcs(tmp_path: Path) -> Iterator[tuple[Monitor, FakeVehicle, socket.socket]]:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    key = _write(tmp_path / "gcs.key", KEY.hex().encode())
    mon = Monitor(
        MonitorConfig(url=f"udpin:127.0.0.1:{port}", tlog_path=tmp_path / "gcs.tlog", signing_key_path=key)
    )
    vehicle = FakeVehicle(port)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker.bind(("127.0.0.1", 0))
    attacker.setblocking(False)
    yield mon, vehicle, attacker
    attacker.close()
    vehicle.close()
    mon.close()


_ARMED_OFFBOARD = (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 6 << 16)


def test_signed_station_refuses_spoofed_and_replayed_telemetry(
    signed_gcs: tuple[Monitor, FakeVehicle, socket.socket],
) -> None:
    mon, vehicle, attacker = signed_gcs
    genuine = vehicle.frame(vehicle.heartbeat(*_ARMED_OFFBOARD))
    attacker_mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    # A forged far-future frame of the vehicle's own stream first: it must not lock the vehicle out.
    forged = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    forged.signing.secret_key, forged.signing.link_id = bytes(32), 1
    forged.signing.timestamp, forged.signing.sign_outgoing = (1 << 48) - 10, True
    attacker.sendto(vehicle.heartbeat(1, 4 << 16 | 6 << 24).pack(forged), vehicle.dest)
    vehicle.sock.sendto(genuine, vehicle.dest)
    assert mon.wait_for(lambda s: s.armed and s.mode == "OFFBOARD", 2.0)
    # "Disarmed, landing": unsigned, then the genuine armed frame replayed, then a genuine disarmed one.
    attacker.sendto(
        vehicle.heartbeat(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4 << 16 | 6 << 24).pack(attacker_mav),
        vehicle.dest,
    )
    attacker.sendto(genuine, vehicle.dest)
    deadline = time.monotonic() + 2.0
    while mon.rejected_signature < 3 and time.monotonic() < deadline:
        mon.poll(0.05)
    assert mon.rejected_signature == 3 and mon.replayed == 1
    assert mon.state.armed and mon.state.mode == "OFFBOARD"
    # The station answers (signed) only the vehicle's address, never the third process's.
    assert mon.wait_for(lambda s: False, 1.2) is False  # time for a heartbeat at 1 Hz
    sent = vehicle.received()
    assert sent and all(d[2] & mavlink2.MAVLINK_IFLAG_SIGNED for d in sent)
    with pytest.raises(BlockingIOError):
        attacker.recv(65535)
    _no_key_in((Path(mon.config.tlog_path or "")).read_bytes().hex())


def test_gcs_cli_refuses_an_open_key_file_without_showing_it(tmp_path: Path) -> None:
    key = _write(tmp_path / "gcs.key", KEY.hex().encode(), 0o644)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation.monitor",
            "--plain",
            "--no-tlog",
            "--duration",
            "1",
            "--port",
            "0",
            "--host",
            "127.0.0.1",
            "--signing-key",
            str(key),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "chmod 600" in out.stderr and str(key) in out.stderr
    _no_key_in(out.stdout + out.stderr)
