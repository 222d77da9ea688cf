"""End to end: the SITL server as a separate process, flown by a plain pymavlink client over loopback."""

from __future__ import annotations

import pytest

from hil.px4_client import Px4Client
from hil.sim_demo import fly_attitude_demo, start_sitl, stop_process

pytestmark = [pytest.mark.slow, pytest.mark.network]


def test_pymavlink_client_flies_the_sitl(udp_ports: dict[str, int], tmp_path) -> None:
    log = tmp_path / "sitl.log"
    sitl = start_sitl(
        "empty", 0, ports=udp_ports, extra=["--metadata", str(tmp_path / "meta.json")], log_path=log
    )
    client = Px4Client(port=udp_ports["onboard"])
    client.abort_reason = lambda: f"SITL exited ({sitl.returncode})" if sitl.poll() is not None else None
    try:
        report = fly_attitude_demo(client, altitude_m=1.5, hover_s=5.0)
    finally:
        client.close()
        code = stop_process(sitl)
    assert report.error == "", f"{report.error}\n{log.read_text()[-3000:]}"
    failed = [name for name, ok in report.checks.items() if not ok]
    assert not failed, f"failed checks: {failed}; report {report}"
    assert report.hover_altitude_error_max_m < 0.2
    assert report.failsafe_mode == "AUTO.LOITER"
    # COM_OF_LOSS_T is 1.0 s: the fallback may not come earlier, and should come soon after.
    assert 0.9 < report.failsafe_detect_s < 2.5
    # SIGTERM shuts the server down cleanly.
    assert code == 0, log.read_text()[-3000:]


def test_garbage_at_both_ports_leaves_it_flying(udp_ports: dict[str, int], tmp_path) -> None:
    import math
    import random
    import socket
    import time

    from pymavlink.dialects.v20 import common as mavlink2

    from hil.px4_client import PX4_MAIN_MODE
    from hil.sim_demo import _AttitudeStreamer, _run_for

    log = tmp_path / "sitl.log"
    sitl = start_sitl("empty", 0, ports=udp_ports, extra=["--no-lidar"], log_path=log)
    client = Px4Client(port=udp_ports["onboard"])
    client.abort_reason = lambda: f"SITL exited ({sitl.returncode})" if sitl.poll() is not None else None
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tel = client.tel
        stream = _AttitudeStreamer(client)
        client.wait_healthy()
        assert client.arm(True) == 0
        for _ in range(10):
            stream.tick()
            client.pump(0.05)
        assert client.set_mode(PX4_MAIN_MODE["OFFBOARD"], tick=stream.tick) == 0
        stream.altitude_ref_m = 1.5
        client.wait(lambda: -tel.position_ned_m[2] > 1.4, 10.0, "climb", tick=stream.tick)
        _run_for(client, 2.0, stream.tick)
        rng = random.Random(7)
        mav = mavlink2.MAVLink(None, srcSystem=66, srcComponent=1)
        valid = mav.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(mav)  # a forced disarm
        errors: list[float] = []
        end = time.monotonic() + 3.0
        sent = 0
        while time.monotonic() < end:
            for port in (udp_ports["onboard_bind"], udp_ports["gcs_bind"]):
                kind = rng.randrange(4)
                if kind == 0:
                    junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
                elif kind == 1:
                    junk = valid[: rng.randrange(1, len(valid))]  # truncated
                elif kind == 2:
                    b = bytearray(valid)
                    b[rng.randrange(len(b))] ^= 0xFF  # bad CRC or header
                    junk = bytes(b)
                else:
                    junk = b"\xfd" + bytes(rng.randrange(256) for _ in range(20))  # v2 magic, garbage
                attacker.sendto(junk, ("127.0.0.1", port))
                sent += 1
            stream.tick()
            client.pump(0.005)
            errors.append(abs(-tel.position_ned_m[2] - 1.5))
        assert sent > 300
        _run_for(client, 1.0, stream.tick, lambda: errors.append(abs(-tel.position_ned_m[2] - 1.5)))
        # Still flying, still in Offboard, still armed, altitude held while under attack.
        assert tel.mode == "OFFBOARD" and tel.armed
        assert max(errors) < 0.2 and math.isfinite(max(errors))
        assert sitl.poll() is None
    finally:
        attacker.close()
        client.close()
        code = stop_process(sitl)
    assert code == 0, log.read_text()[-3000:]
    import re

    counters = dict(
        re.findall(r"(\w+)=(\d+)", log.read_text().split("MAVLink counters:")[-1].splitlines()[0])
    )
    # The junk was seen, counted and dropped; none of it was taken as a command (the vehicle stayed armed).
    assert int(counters["malformed"]) > 100
