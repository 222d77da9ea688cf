"""MAVLink 2 signing end to end: the SITL, the onboard runtime and the ground station share a key; a third
process without it attacks mid-flight over loopback.

Processes: ``latentpilot-sim`` with ``--onboard-signing-key``/``--gcs-signing-key``, ``latentpilot-onboard``
with ``--signing-key`` (flying three goals in the empty fixture), the ground station (``Monitor`` with its
key, in the test process) and ``tests/security/mavlink_attacker.py``. A tap between the autopilot and the
onboard runtime (a network sniffer's view) and the ground station's own .tlog (a leaked log) give the
attacker genuine signed frames to replay.

Asserted: no attack frame takes effect (still armed, still OFFBOARD, altitude held, MPC_THR_HOVER unchanged,
the mission completes), the autopilot counts each kind of refusal exactly (its shutdown log line), the onboard
runtime counts the unsigned and replayed frames and the signed command from an unconfigured id, the ground
station counts the spoofed heartbeats, nobody answers the attacker, and the key appears in no log.
"""

from __future__ import annotations

import json
import math
import os
import re
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from groundstation.monitor import Monitor, MonitorConfig
from groundstation.tlog import read_tlog
from hil.sim_demo import start_sitl, stop_process
from hil.udp_relay import UdpRelay
from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
from tests.conftest import free_udp_ports

pytestmark = [pytest.mark.slow, pytest.mark.network]

KEY = bytes.fromhex("5d1b0e7a9c33f2a86e40d7b1c2f95a0e3b8d6c14a7f2e9015c3d8b6a4e7f1029")
SETPOINTS = 50  # zero-thrust setpoints per link and kind
_EPOCH = 1420070400


class Tap:
    """A transparent UDP bridge between the autopilot's onboard link and the onboard runtime, recording both
    directions: what a sniffer on the vehicle's network sees."""

    def __init__(self, listen_port: int, onboard_port: int) -> None:
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a.bind(("127.0.0.1", listen_port))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.b.bind(("127.0.0.1", 0))
        self.onboard = ("127.0.0.1", onboard_port)
        self.autopilot: tuple[str, int] | None = None
        self.to_onboard: list[bytes] = []
        self.to_autopilot: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.a, self.b], [], [], 0.05)
            for s in ready:
                try:
                    data, source = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.a:
                    self.autopilot = source
                    self.to_onboard.append(data)
                    self.b.sendto(data, self.onboard)
                elif self.autopilot is not None:
                    self.to_autopilot.append(data)
                    self.a.sendto(data, self.autopilot)

    def frames(self, towards: str, msg_id: int) -> list[bytes]:
        seen = list(self.to_autopilot if towards == "autopilot" else self.to_onboard)
        return [
            d for d in seen if len(d) > 12 and d[0] == 0xFD and int.from_bytes(d[7:10], "little") == msg_id
        ]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.a.close()
        self.b.close()


def _signed_frame(msg: Any, sysid: int, compid: int, link_id: int, offset_s: float = 0.0) -> str:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.signing.secret_key = KEY
    mav.signing.link_id = link_id
    mav.signing.timestamp = int((time.time() + offset_s - _EPOCH) * 100_000)
    mav.signing.sign_outgoing = True
    return bytes(msg.pack(mav)).hex()


def _counters(line_start: str, text: str) -> dict[str, int]:
    m = re.search(re.escape(line_start) + r"(.*)$", text, re.MULTILINE)
    assert m, text[-3000:]
    return {k: int(v) for k, v in (kv.split("=") for kv in m.group(1).split())}


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[dict[str, Any]]:
    ob, tap_port, ob_bind, gcs, gcs_bind, sim_lidar, lidar = free_udp_ports(7)
    key = tmp_path / "mavlink.key"
    key.write_text(KEY.hex() + "\n")
    key.chmod(0o600)
    meta = tmp_path / "os1.json"
    procs: list[subprocess.Popen[bytes]] = []
    tap = Tap(tap_port, ob)
    # As in tests/onboard/test_sitl_onboard.py: the relay's large receive buffer absorbs the LiDAR bursts a
    # starved onboard process would otherwise lose on a loaded machine.
    relay = UdpRelay(sim_lidar, lidar)
    mon = Monitor(
        MonitorConfig(url=f"udpin:127.0.0.1:{gcs}", tlog_path=tmp_path / "gcs.tlog", signing_key_path=key)
    )
    try:
        procs.append(
            start_sitl(
                "empty",
                0,
                ports={
                    "onboard": tap_port,
                    "onboard_bind": ob_bind,
                    "gcs": gcs,
                    "gcs_bind": gcs_bind,
                    "lidar": sim_lidar,
                },
                extra=[
                    "--metadata",
                    str(meta),
                    "--onboard-signing-key",
                    str(key),
                    "--gcs-signing-key",
                    str(key),
                ],
                log_path=tmp_path / "sitl.log",
            )
        )
        yield {
            "tmp": tmp_path,
            "key": key,
            "meta": meta,
            "ports": {
                "onboard": ob,
                "onboard_bind": ob_bind,
                "gcs": gcs,
                "gcs_bind": gcs_bind,
                "lidar": lidar,
            },
            "tap": tap,
            "mon": mon,
            "procs": procs,
        }
    finally:
        for p in reversed(procs):
            stop_process(p)
        mon.close()
        tap.close()
        relay.close()


def test_a_third_process_cannot_steer_arm_switch_or_reconfigure_a_signed_vehicle(
    stack: dict[str, Any],
) -> None:
    tmp: Path = stack["tmp"]
    mon: Monitor = stack["mon"]
    tap: Tap = stack["tap"]
    ports = stack["ports"]
    sitl = stack["procs"][0]
    assert mon.wait_for(lambda s: s.mode == "AUTO.LOITER" and s.home_alt_amsl_m is not None, 30.0), (
        tmp / "sitl.log"
    ).read_text()[-3000:]
    # Signed operator commands before the flight (harmless on the ground): the .tlog keeps them, signatures
    # and all, for the attacker to replay in the air, where a disarm would drop the vehicle.
    assert mon.run_command("hold").accepted
    mon.run_command("disarm")
    hover = mon.read_param("MPC_THR_HOVER")
    assert hover is not None

    enc, agent = tmp / "encoder.onnx", tmp / "agent.onnx"
    build_test_encoder(enc)
    build_go_to_goal_agent(agent, a_max_m_s2=3.0)
    end = time.monotonic() + 20
    while not stack["meta"].exists() and time.monotonic() < end:
        time.sleep(0.1)
    onboard_log = open(tmp / "onboard.log", "wb")  # noqa: SIM115
    onboard = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "onboard.cli",
            "--autopilot",
            f"udpin:127.0.0.1:{ports['onboard']}",
            "--signing-key",
            str(stack["key"]),
            "--lidar-host",
            "127.0.0.1",
            "--lidar-port",
            str(ports["lidar"]),
            "--lidar-metadata",
            str(stack["meta"]),
            "--encoder",
            str(enc),
            "--agent",
            str(agent),
            "--goals",
            "6,0,1.5;0,0,1.5;6,0,1.5",
            "--lidar-clock",
            "autopilot",
            "--summary-json",
            str(tmp / "summary.json"),
            "--duration",
            "100",
        ],
        stdout=onboard_log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    stack["procs"].append(onboard)
    # The attacker is started now and waits: its interpreter start-up must not load the CPUs mid-flight.
    attacker_path = Path(__file__).with_name("mavlink_attacker.py")
    attacker = subprocess.Popen(
        [
            sys.executable,
            str(attacker_path),
            "--plan",
            str(tmp / "plan.json"),
            "--out",
            str(tmp / "attack.json"),
            "--setpoints",
            str(SETPOINTS),
            "--wait-stdin",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    stack["procs"].append(attacker)

    def steady(s: Any) -> bool:
        return s.mode == "OFFBOARD" and s.armed and s.altitude_m > 1.0

    assert mon.wait_for(steady, 60.0), (tmp / "onboard.log").read_text()[-3000:]
    steady_since = time.monotonic()
    while time.monotonic() - steady_since < 1.0:  # a second of undisturbed offboard flight first
        mon.poll(0.02)
        assert steady(mon.state), (tmp / "onboard.log").read_text()[-3000:]

    # The attack plan: addresses, and the genuine frames a sniffer and a leaked log provide.
    gcs_cmds = [
        m.get_msgbuf().hex()
        for _, m in read_tlog(tmp / "gcs.tlog")
        if m.get_type() == "COMMAND_LONG" and m.get_srcSystem() == 255
    ]
    setpoints = tap.frames("autopilot", mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET)[-10:]
    autopilot_frames = tap.frames("onboard", mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)[-5:]
    assert len(gcs_cmds) >= 2 and len(setpoints) == 10 and len(autopilot_frames) == 5
    disarm = mavlink2.MAVLink_command_long_message(
        1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0
    )
    reposition = mavlink2.MAVLink_command_long_message(
        1, 191, mavlink2.MAV_CMD_DO_REPOSITION, 0, 0, 0, 0, 0, 0, 0, 0
    )
    plan = {
        "autopilot_onboard": ["127.0.0.1", ports["onboard_bind"]],
        "autopilot_gcs": ["127.0.0.1", ports["gcs_bind"]],
        "onboard": ["127.0.0.1", ports["onboard"]],
        "gcs": ["127.0.0.1", ports["gcs"]],
        "replay_onboard": [d.hex() for d in setpoints],
        "replay_gcs": gcs_cmds,
        # Correctly signed but two minutes old, on a stream never seen: a capture from an earlier session.
        "to_autopilot_onboard": [_signed_frame(disarm, 1, 191, 77, offset_s=-120.0)],
        # The autopilot's own telemetry replayed to the onboard runtime, and a signed command from a
        # component that holds the key but is not a configured ground station (system 77).
        "to_onboard": [d.hex() for d in autopilot_frames] + [_signed_frame(reposition, 77, 190, 3)],
    }
    (tmp / "plan.json").write_text(json.dumps(plan))
    assert attacker.stdin is not None
    attacker.stdin.write("go\n")
    attacker.stdin.close()
    # Watch the vehicle through the attack and a second after it.
    lowest, modes, disarmed = math.inf, set(), False
    deadline = time.monotonic() + 60
    while attacker.poll() is None and time.monotonic() < deadline:
        mon.poll(0.02)
        lowest = min(lowest, mon.state.altitude_m)
        modes.add(mon.state.mode)
        disarmed |= not mon.state.armed
    attacker_out = attacker.stdout.read() if attacker.stdout is not None else ""
    attacker.wait(10)
    assert attacker.returncode == 0, attacker_out
    calm = time.monotonic() + 1.0
    while time.monotonic() < calm:
        mon.poll(0.02)
        lowest = min(lowest, mon.state.altitude_m)
        modes.add(mon.state.mode)
        disarmed |= not mon.state.armed
    result = json.loads((tmp / "attack.json").read_text())
    sent = result["sent"]
    assert sent["unsigned"] == sent["bad_signature"] == 2 * (SETPOINTS + 4), sent
    assert not disarmed and modes <= {"OFFBOARD"}, (modes, (tmp / "onboard.log").read_text()[-2000:])
    assert lowest > 0.8  # 100 zero-thrust setpoints taken would have dropped it
    assert mon.read_param("MPC_THR_HOVER") == hover
    assert result["received"] == [], "someone answered the attacker"
    assert mon.rejected_signature == sent["gcs_unsigned"] == 5 and mon.state.armed

    # The onboard runtime keeps flying its own setpoints to the end of the mission.
    try:
        code = onboard.wait(90)
    except subprocess.TimeoutExpired:
        pytest.fail((tmp / "onboard.log").read_text()[-3000:])
    onboard_text = (tmp / "onboard.log").read_text()
    assert code == 0, onboard_text[-3000:]
    summary = json.loads((tmp / "summary.json").read_text())
    assert summary["goals_reached"] == 3 and summary["reason"] == "mission complete, landed", summary
    link = _counters("autopilot link counters: ", onboard_text)
    assert link["replayed"] == 5 and link["rejected_commands"] == 1, link
    assert link["bad_signature"] == sent["onboard_unsigned"] + 5, link

    stop_process(sitl)
    sitl_text = (tmp / "sitl.log").read_text()
    ap = _counters("MAVLink counters: ", sitl_text)
    expected = {
        "signature_unsigned": sent["unsigned"],
        "signature_bad": sent["bad_signature"],
        "signature_replay": sent["replay"],
        "signature_stale": 1,
    }
    assert {k: ap[k] for k in expected} == expected, ap
    assert ap["signature_rejected"] == sum(expected.values())
    assert ap["handler_error"] == 0

    # The key is in no log: not raw, not as hex (either case), not the file's text.
    for name in ("sitl.log", "onboard.log", "gcs.tlog"):
        data = (tmp / name).read_bytes()
        assert KEY not in data and KEY.hex().encode() not in data.lower(), name
    events = " ".join(text for _, text in mon.events) + attacker_out
    assert KEY.hex() not in events.lower()


def test_sitl_refuses_to_start_with_an_open_key_file(tmp_path: Path) -> None:
    key = tmp_path / "mavlink.key"
    key.write_text(KEY.hex())
    key.chmod(0o644)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_bridge.server",
            "--onboard-signing-key",
            str(key),
            "--duration",
            "1",
            "--onboard-bind-port",
            "0",
            "--gcs-bind-port",
            "0",
            "--no-lidar",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert out.returncode == 2 and "chmod 600" in out.stderr
    assert KEY.hex() not in (out.stdout + out.stderr).lower()
