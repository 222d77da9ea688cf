"""A third process on the vehicle's network, for the signing end-to-end test: it holds no key.

It sends, to the autopilot's onboard and GCS ports, every setpoint-affecting message unsigned and signed with
a key of its own (SET_ATTITUDE_TARGET with zero thrust, arm, force-disarm, DO_SET_MODE Land, PARAM_SET), then
replays signed datagrams it captured earlier (given in the plan), to the link they were captured on and to
the other one; to the onboard runtime's port it sends unsigned commands and the given captured frames; and
to the ground station's port unsigned "disarmed, landing" heartbeats. It then listens for a while: nobody
should answer it. What it sent and received goes to ``--out`` as JSON.

Usage: ``python tests/security/mavlink_attacker.py --plan plan.json --out result.json``; the plan holds the
addresses (``autopilot_onboard``, ``autopilot_gcs``, ``onboard``, ``gcs``: ``[host, port]``) and hex frames
(``replay_onboard``, ``replay_gcs``: captured on those links; ``to_autopilot_onboard``, ``to_onboard``: frames
to send as they are).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

_EPOCH = 1420070400
_FORCE = 21196.0


def _mav(sysid: int, compid: int, key: bytes | None) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = 0
        mav.signing.timestamp = int((time.time() - _EPOCH) * 100_000)
        mav.signing.sign_outgoing = True
    return mav


def _hostile(mav: mavlink2.MAVLink, setpoints: int) -> list[bytes]:
    """Zero-thrust setpoints, arm, force-disarm, Land, and a hover-thrust change: each would be felt."""
    msgs: list[Any] = [
        mavlink2.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.0)
        for _ in range(setpoints)
    ]
    msgs += [
        mavlink2.MAVLink_command_long_message(
            1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        ),
        mavlink2.MAVLink_command_long_message(
            1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, _FORCE, 0, 0, 0, 0, 0
        ),
        mavlink2.MAVLink_command_long_message(
            1,
            1,
            mavlink2.MAV_CMD_DO_SET_MODE,
            0,
            mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            4,
            6,
            0,
            0,
            0,
            0,
        ),
        mavlink2.MAVLink_param_set_message(1, 1, b"MPC_THR_HOVER", 0.8, mavlink2.MAV_PARAM_TYPE_REAL32),
    ]
    out = []
    for msg in msgs:
        out.append(bytes(msg.pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    return out


def main(argv: list[str] | None = None) -> int:
    """Runs the attack of ``--plan``; returns 0."""
    p = argparse.ArgumentParser()
    p.add_argument("--plan", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--setpoints", type=int, default=50, help="zero-thrust setpoints per port and kind")
    p.add_argument("--listen", type=float, default=1.0, help="seconds to listen for answers at the end")
    p.add_argument(
        "--wait-stdin", action="store_true", help="start when a line arrives on stdin (started ahead of time)"
    )
    args = p.parse_args(argv)
    if args.wait_stdin:
        sys.stdin.readline()
    with open(args.plan) as f:
        plan = json.load(f)
    addr = {
        k: (str(v[0]), int(v[1]))
        for k, v in plan.items()
        if k in ("autopilot_onboard", "autopilot_gcs", "onboard", "gcs")
    }
    frames = {
        k: [bytes.fromhex(h) for h in plan.get(k, [])]
        for k in ("replay_onboard", "replay_gcs", "to_autopilot_onboard", "to_onboard")
    }
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sent: dict[str, int] = {}

    def send(kind: str, frame: bytes, dest: tuple[str, int]) -> None:
        sock.sendto(frame, dest)
        sent[kind] = sent.get(kind, 0) + 1
        time.sleep(0.002)  # a steady stream, not one burst a socket buffer could drop

    own_key = os.urandom(32)  # signed, but not with the vehicle's key
    for link, src in (("autopilot_onboard", (1, 191)), ("autopilot_gcs", (255, 190))):
        for frame in _hostile(_mav(*src, None), args.setpoints):
            send("unsigned", frame, addr[link])
        for frame in _hostile(_mav(*src, own_key), args.setpoints):
            send("bad_signature", frame, addr[link])
    # Captured genuine frames, sent again: on their own link and across to the other one.
    for frame in frames["replay_onboard"]:
        send("replay", frame, addr["autopilot_onboard"])
        send("replay", frame, addr["autopilot_gcs"])
    for frame in frames["replay_gcs"]:
        send("replay", frame, addr["autopilot_gcs"])
        send("replay", frame, addr["autopilot_onboard"])
    for frame in frames["to_autopilot_onboard"]:
        send("given_autopilot", frame, addr["autopilot_onboard"])
    # The onboard runtime: commands to component 191 as if from the ground station, unsigned.
    gcs_mav = _mav(255, 190, None)
    for cmd in (mavlink2.MAV_CMD_DO_REPOSITION, mavlink2.MAV_CMD_NAV_LAND, mavlink2.MAV_CMD_DO_SET_MODE):
        frame = mavlink2.MAVLink_command_long_message(1, 191, cmd, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs_mav)
        send("onboard_unsigned", bytes(frame), addr["onboard"])
    for frame in frames["to_onboard"]:
        send("given_onboard", frame, addr["onboard"])
    # The ground station: "disarmed, landing", unsigned.
    hb_mav = _mav(1, 1, None)
    for _ in range(5):
        hb = mavlink2.MAVLink_heartbeat_message(
            2, 12, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4 << 16 | 6 << 24, 4, 3
        )
        send("gcs_unsigned", bytes(hb.pack(hb_mav)), addr["gcs"])
    # Does anybody talk back to us?
    sock.settimeout(0.1)
    received: list[list[Any]] = []
    end = time.monotonic() + args.listen
    while time.monotonic() < end:
        try:
            data, source = sock.recvfrom(65535)
        except TimeoutError:
            continue
        received.append([source[0], source[1], len(data)])
    sock.close()
    with open(args.out, "w") as f:
        json.dump({"sent": sent, "received": received}, f)
    print(f"attacker: sent {sent}, received {len(received)} datagrams")
    return 0


if __name__ == "__main__":
    sys.exit(main())
