"""MAVLink 2 signing and source checks of the onboard autopilot link, against a third process's traffic.

A fake autopilot (with the key) and an attacker socket (without it, or with it but a wrong id) talk to one
``AutopilotLink`` over loopback: forged frames must not poison the replay table, captured frames replayed
must be refused and counted, the attacker must not receive our stream, commands from unconfigured
system/component ids are dropped and counted, and our signing clock keeps up with the wall clock.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from onboard.io.autopilot_link import AutopilotLink
from tests.conftest import signed_encoder, signing_ticks
from tests.onboard.test_autopilot_link import FakeAutopilot, _fake_wait, _key_file, _pump

pytestmark = pytest.mark.network

_KEY = bytes(range(7, 39))


def _position(t_ms: int) -> Any:
    return mavlink2.MAVLink_local_position_ned_message(t_ms, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)


@pytest.fixture()
def signed(tmp_path: Path) -> Iterator[tuple[AutopilotLink, FakeAutopilot, socket.socket]]:
    link = AutopilotLink(
        "udpin:127.0.0.1:0", signing_key_path=_key_file(tmp_path, _KEY), allowed_gcs_compids=(190,)
    )
    addr = link.local_address
    assert addr is not None
    fake = FakeAutopilot(addr[1], key=_KEY)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker.bind(("127.0.0.1", 0))
    attacker.setblocking(False)
    yield link, fake, attacker
    attacker.close()
    fake.close()
    link.close()


def test_a_forged_far_future_frame_does_not_lock_out_the_autopilot(signed: Any) -> None:
    link, fake, attacker = signed
    dest = fake.dest
    # Same stream as the autopilot's (link id 1, system 1, component 1), timestamp at the end of time, wrong
    # key: pymavlink's own check would store that timestamp and refuse every genuine frame after it.
    forged = signed_encoder(1, 1, bytes(32), link_id=1)
    forged.signing.timestamp = (1 << 48) - 10
    attacker.sendto(_position(1).pack(forged), dest)
    _pump(link, lambda r: link.stats.bad_signature >= 1)
    fake.send(_position(2))
    res = _pump(link, lambda r: bool(r.position))
    assert [p.time_s for p in res.position] == [pytest.approx(0.002)]
    assert link.stats.bad_signature == 1 and link.stats.replayed == 0


def test_replayed_and_stale_frames_are_refused_and_counted(signed: Any) -> None:
    link, fake, attacker = signed
    captured = _position(10).pack(fake.mav)
    fake.send_raw(captured)
    assert _pump(link, lambda r: bool(r.position)).position[0].time_s == pytest.approx(0.010)
    # The same datagram again, from another address: the stream's timestamp has moved on.
    attacker.sendto(captured, fake.dest)
    # A correctly signed frame of a stream never seen, two minutes old: a capture from an earlier session.
    attacker.sendto(_position(11).pack(signed_encoder(1, 1, _KEY, link_id=9, offset_s=-120.0)), fake.dest)
    res = _pump(link, lambda r: link.stats.replayed >= 2, timeout_s=1.0)
    assert not res.position
    assert link.stats.replayed == 2 and link.stats.bad_signature == 2
    fake.send(_position(12))
    assert _pump(link, lambda r: bool(r.position)).position[0].time_s == pytest.approx(0.012)


def test_the_stream_goes_only_to_the_signed_autopilot_address(signed: Any) -> None:
    link, fake, attacker = signed
    attacker.sendto(
        _position(1).pack(signed_encoder(1, 1, None)), fake.dest
    )  # unsigned junk from a third process
    fake.send(fake.heartbeat())
    _pump(link, lambda r: r.status is not None)
    attacker.sendto(
        mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(signed_encoder(255, 190, None)), fake.dest
    )
    for _ in range(5):
        assert link.send_attitude_target([1.0, 0.0, 0.0, 0.0], 0.5)
    sat = _fake_wait(fake, "SET_ATTITUDE_TARGET", link=link)
    assert sat._raw[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    time.sleep(0.05)
    with pytest.raises(BlockingIOError):
        attacker.recv(65535)  # pymavlink's udpin would have sent it every frame since its first datagram


def test_commands_from_unconfigured_ids_are_dropped_and_counted(signed: Any) -> None:
    link, fake, _attacker = signed
    fake.send(fake.heartbeat())
    _pump(link, lambda r: r.status is not None)

    def command(sysid: int, compid: int, cmd: int) -> None:
        # Correctly signed: the sender holds the key, so only the id check can refuse it.
        mav = signed_encoder(sysid, compid, _KEY, link_id=3)
        fake.send(mavlink2.MAVLink_command_long_message(1, 191, cmd, 0, 0, 0, 0, 0, 0, 0, 0), mav)

    command(77, 190, mavlink2.MAV_CMD_DO_REPOSITION)  # unknown system
    command(255, 1, mavlink2.MAV_CMD_NAV_LAND)  # an allowed GCS system, but not component 190
    command(255, 190, mavlink2.MAV_CMD_DO_SET_MODE)  # the configured ground station
    res = _pump(link, lambda r: bool(r.incoming_commands) and link.stats.rejected_commands >= 2)
    assert [(c.command, c.source_system, c.source_component) for c in res.incoming_commands] == [
        (mavlink2.MAV_CMD_DO_SET_MODE, 255, 190)
    ]
    assert link.stats.rejected_commands == 2


def test_the_signing_clock_follows_the_wall_clock(signed: Any) -> None:
    link, fake, _attacker = signed
    fake.send(fake.heartbeat())
    _pump(link, lambda r: r.status is not None)
    # As after a long wait for the autopilot: pymavlink adds only 1 per frame to its start-up timestamp.
    link._mav.signing.timestamp = signing_ticks(-600.0)
    fake.drain()
    before = signing_ticks()
    assert link.send_heartbeat()
    hb = _fake_wait(fake, "HEARTBEAT", link=link)
    timestamp = int.from_bytes(hb._raw[-12:-6], "little")
    assert timestamp >= before
